# Benchmark v1 task Ring10TV-v1: fast, large time variation of the coefficients (amplitude 0.5 at 3
# rad/s).
# The env keywords are the benchmark's: get_task('Ring10TV-v1').make_env_kwargs("learner")
# (scale-free observations, the log_error reward, the rk4 x4 integrator); keys beside
# 'benchmark' override them.
benchmark: Ring10TV-v1
