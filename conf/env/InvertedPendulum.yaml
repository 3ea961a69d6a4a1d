# gymnasium task
label: InvertedPendulum
name: InvertedPendulum-v5
