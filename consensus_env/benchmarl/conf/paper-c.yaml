# The paper's 3-agent line graph, coefficient case (c) of Remark 1, its fixed initial states.
scenario: paper-c
dt: 0.01
max_cycles: 500
