# open-loop unstable plant (alpha in d_i U(0.25, 0.75), beta in U(0.75, 1.5)) with actuators saturating at u_max = 1
benchmark: Ring10Sat-v1
