# Random sinusoidally time-varying coefficients on a 10-agent ring.
scenario: time-varying
dt: 0.01
max_cycles: 500
