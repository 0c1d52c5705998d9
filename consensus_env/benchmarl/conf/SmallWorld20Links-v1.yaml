# Benchmark v1 task SmallWorld20Links-v1: Markov link failures (mean up 2 s, down 0.5 s) on a
# 20-agent small-world graph.
# The env keywords are the benchmark's: get_task('SmallWorld20Links-v1').make_env_kwargs("learner")
# (scale-free observations, the log_error reward, the rk4 x5 integrator); keys beside
# 'benchmark' override them.
benchmark: SmallWorld20Links-v1
