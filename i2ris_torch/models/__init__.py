"""Models: GMM-GMR, the simulated plant and the RBF identifier."""
