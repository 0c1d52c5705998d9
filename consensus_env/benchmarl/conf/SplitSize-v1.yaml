# size transfer: train on a 20-agent small-world graph, test on 50 and 100 agents (other graphs of the family)
benchmark: SplitSize-v1
