# No final greedy step: the evaluated and saved policy is the trained one.
objective: none
