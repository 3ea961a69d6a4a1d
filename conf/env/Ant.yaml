# gymnasium task
label: Ant
name: Ant-v5
