# MPPI search space around configs/tuned.yaml (python eval/tune.py configs/tuned.yaml
# --space configs/spaces/mppi.yaml --controller MPPI). One entry per dotted config key:
# {low, high[, log][, step][, type: int|float]} or {choices: [...]}; eval/tune.py checks every
# key, bound and choice against the config schema before the first trial.
mppi.noise_std: {low: 0.003, high: 0.05, log: true}   # exploration noise [rad]
mppi.horizon: {low: 5, high: 20, type: int}             # preview / rollout length
mppi.num_samples: {choices: [256, 512, 1024]}           # M <= 1024 (~1 ms per step compiled)
mppi.target_ess_fraction: {low: 0.02, high: 0.5, log: true}  # adaptive temperature target
estimator.process_noise_min: {low: 0.0003, high: 0.03, log: true}
rbf.num_basis: {choices: [10, 15, 20]}                  # other than 15: fitted per trial
mppi.feedforward: {choices: ["off", nominal, mixture]}  # search around the model's inverse
