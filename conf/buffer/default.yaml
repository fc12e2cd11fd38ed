size: 50000
