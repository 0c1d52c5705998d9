# information transfer: train with exact neighbour values, test with noise, delay, quantisation and all of them under Markov link failures
benchmark: SplitInformation-v1
