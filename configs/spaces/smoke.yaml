# A tiny search space for tests and quick checks on configs/smoke.yaml (MPPI, seconds a trial).
mppi.noise_std: {low: 0.005, high: 0.05, log: true}
mppi.horizon: {low: 5, high: 12}
mppi.num_samples: {choices: [32, 64]}
