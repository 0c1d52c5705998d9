# 10-agent ring, random constant coefficients (the paper's setting)
benchmark: Ring10-v1
