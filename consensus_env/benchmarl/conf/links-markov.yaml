# Time-varying coefficients on a 10-agent ring under Markov link failures (mean up 5 s, down 0.5 s);
# a lost link drops out of the plant and of the agents' observations.
scenario: time-varying
dt: 0.01
max_cycles: 500
link_model: markov
link_mean_up: 5.0
link_mean_down: 0.5
