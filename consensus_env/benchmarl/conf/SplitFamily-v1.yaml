# graph-family transfer: train on a 20-agent small-world graph, test on a ring, a grid, an Erdos-Renyi and a scale-free graph of 20 agents
benchmark: SplitFamily-v1
