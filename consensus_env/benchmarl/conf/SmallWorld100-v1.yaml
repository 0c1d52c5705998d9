# 100 agents on a small-world graph, random constant coefficients
benchmark: SmallWorld100-v1
