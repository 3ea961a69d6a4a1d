# gymnasium task
label: InvertedDoublePendulum
name: InvertedDoublePendulum-v5
