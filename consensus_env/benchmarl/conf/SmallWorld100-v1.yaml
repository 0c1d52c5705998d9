# Benchmark v1 task SmallWorld100-v1: 100 agents on a small-world graph, random constant
# coefficients.
# The env keywords are the benchmark's: get_task('SmallWorld100-v1').make_env_kwargs("learner")
# (scale-free observations, the log_error reward, the rk4 x6 integrator); keys beside
# 'benchmark' override them.
benchmark: SmallWorld100-v1
