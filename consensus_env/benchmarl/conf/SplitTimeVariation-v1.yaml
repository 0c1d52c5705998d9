# time-variation transfer: train with constant coefficients, test with sinusoidal (amplitude 0.2 at 1 rad/s, 0.5 at 3 rad/s) and smooth random ones
benchmark: SplitTimeVariation-v1
