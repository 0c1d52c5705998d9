# Benchmark v1 task Ring10-v1: 10-agent ring, random constant coefficients (the paper's setting).
# The env keywords are the benchmark's: get_task('Ring10-v1').make_env_kwargs("learner")
# (scale-free observations, the log_error reward, the exact integrator); keys beside
# 'benchmark' override them.
benchmark: Ring10-v1
