# gymnasium task
label: Swimmer
name: Swimmer-v5
