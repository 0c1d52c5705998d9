# sanity: the paper's 3-agent line with Remark 1 case (d) coefficients, random x0
benchmark: Paper3-v1
