# scale transfer: train on a 20-agent small-world graph, test unchanged on 1,000 and 10,000 agents of the same family
benchmark: SmallWorldScale-v2
