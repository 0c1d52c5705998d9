# The paper's 3-agent line graph, coefficient case (d) of Remark 1, its fixed initial states.
scenario: paper-d
dt: 0.01
max_cycles: 500
