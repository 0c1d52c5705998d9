# link-failure transfer: train under mild Markov failures (mean up 5 s, down 0.5 s), test without, under harsher Markov and Bernoulli failures and under switching through two halves and three thirds of the edges (each disconnected)
benchmark: SplitLinks-v1
