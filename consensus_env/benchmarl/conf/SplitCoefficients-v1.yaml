# coefficient transfer: train with coefficients in U(0.5, 1.5), test with wider ranges and 30 % antagonistic edges
benchmark: SplitCoefficients-v1
