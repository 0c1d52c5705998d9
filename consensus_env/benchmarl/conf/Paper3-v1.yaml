# Benchmark v1 task Paper3-v1: sanity: the paper's 3-agent line with Remark 1 case (d) coefficients,
# random x0.
# The env keywords are the benchmark's: get_task('Paper3-v1').make_env_kwargs("learner")
# (scale-free observations, the log_error reward, the exact integrator); keys beside
# 'benchmark' override them.
benchmark: Paper3-v1
