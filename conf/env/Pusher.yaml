# gymnasium task
label: Pusher
name: Pusher-v5
