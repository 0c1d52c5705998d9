# Time-varying coefficients on a 10-agent ring; neighbour values arrive 2 steps late with
# Gaussian noise (std 0.02) and quantised to 0.02.
scenario: time-varying
dt: 0.01
max_cycles: 500
obs_noise_std: 0.02
delay_steps: 2
quantisation_step: 0.02
