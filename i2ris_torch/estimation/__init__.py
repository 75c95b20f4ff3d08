"""State estimation: the batched linear Kalman step and the tip-angle estimate."""
