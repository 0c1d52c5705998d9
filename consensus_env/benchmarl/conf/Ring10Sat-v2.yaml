# open-loop unstable plant (alpha in d_i U(0.25, 0.75), beta in U(0.75, 1.5)) with actuators saturating at u_max = 1; plain observations, u = u_max a; initial states every classical controller keeps bounded
benchmark: Ring10Sat-v2
