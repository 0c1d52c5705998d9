# Markov link failures (mean up 2 s, down 0.5 s) on a 20-agent small-world graph
benchmark: SmallWorld20Links-v1
