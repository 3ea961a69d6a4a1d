# gymnasium task
label: HalfCheetah
name: HalfCheetah-v5
