# gymnasium task
label: Walker2d
name: Walker2d-v5
