# Benchmark v1 task Ring10Sat-v1: open-loop unstable plant (alpha in d_i U(0.25, 0.75), beta in
# U(0.75, 1.5)) with actuators saturating at u_max = 1.
# The env keywords are the benchmark's: get_task('Ring10Sat-v1').make_env_kwargs("learner")
# (scale-free observations, the log_error reward, the exact integrator); keys beside
# 'benchmark' override them.
benchmark: Ring10Sat-v1
