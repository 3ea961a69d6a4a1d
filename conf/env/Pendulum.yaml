# gymnasium task
label: Pendulum
name: Pendulum-v1
