# Random coefficients on a 10-agent ring, 30% of the edges antagonistic (negative beta).
scenario: antagonistic
dt: 0.01
max_cycles: 500
