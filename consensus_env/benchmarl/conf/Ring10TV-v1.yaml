# fast, large time variation of the coefficients (amplitude 0.5 at 3 rad/s)
benchmark: Ring10TV-v1
