# gymnasium task
label: Hopper
name: Hopper-v5
