# gymnasium task
label: Humanoid
name: Humanoid-v5
