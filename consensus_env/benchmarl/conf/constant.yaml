# Random constant coefficients on a 10-agent ring, random initial states per episode.
scenario: constant
dt: 0.01
max_cycles: 500
