# noisy (std 0.05) neighbour values, 3 steps (0.15 s) late, on a 20-agent small-world graph
benchmark: SmallWorld20Noisy-v1
