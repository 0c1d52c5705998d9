# Benchmark v1 task SmallWorld20Noisy-v1: noisy (std 0.05) neighbour values, 3 steps (0.15 s) late,
# on a 20-agent small-world graph.
# The env keywords are the benchmark's: get_task('SmallWorld20Noisy-v1').make_env_kwargs("learner")
# (scale-free observations, the log_error reward, the exact integrator); keys beside
# 'benchmark' override them.
benchmark: SmallWorld20Noisy-v1
