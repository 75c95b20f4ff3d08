# The toolkit's recommended settings (docs/method.md §8–§9). Every choice below was measured against
# the paper preset on the five references (README "Tuning"); the quality targets of the
# eval issue are stated on this config: best MPPI within 1.15x of the noise floor (mean over
# repeats, every reference and DoF) and no worse than MPC on the same model.
name: tuned

gmr:
  num_components: 15          # the plant is the paper's; nothing to tune there

plant:
  disturbance: output         # same disturbances as configs/paper.yaml
  load_coeff: 0.03
  load_unit: rad

noise:                        # one noise model: plant, identifier's Kalman R and estimator
  process_coeff: 0.02         # Q_k = 0.02 |x_model| (a variance, deg^2; paper Sec. III)
  camera_var: 0.01            # camera noise variance r (deg^2)

rbf:
  # 15 basis functions instead of 10: the 10-basis identifier under-fits the plant's slope
  # range (docs/method.md §11, trap 6); 15 gave the lowest ratio (20 and 25 were within 1-2%, 40 worse).
  num_basis: 15
  init: pretrained            # least squares on the bench data instead of w0 ~ N(0, I)

kalman:
  preset: default             # R from the noise law; the paper's R' chases noise (docs/method.md §4)
  measurement: increment      # z = dx, H = u phi: no division by u ~ 0

cost:                         # the paper's weights
  state_weight: 0.2
  control_weight: 0.6
  terminal_weight: 17.0

mppi:
  # torch.randn's noise, with which this config's documented results were measured. The
  # library default `counter` (docs/method.md §5) computes the noise in the step: the same
  # distribution and statistically the same results, a faster step (README "Benchmarks").
  noise_source: torch
  num_samples: 1024           # M <= 1024; ~1 ms per step compiled on one CPU thread
  horizon: 10                 # preview of 10 points is enough; 20 adds sampled tail noise
  noise_std: 0.01             # 0.005 under-explores (1.23x), 0.02 and up are coarser
  sampling: gaussian          # around the warm-started nominal; the random walk drifts
  adaptive_temperature: true  # lambda per step and DoF so that ESS = 10% of M (paper's
  target_ess_fraction: 0.1    # lambda = 0.01 gives ESS = 1: best-of-M, docs/method.md §11)
  # Half of the samples around the model's inverse along the previewed reference (docs/
  # method.md §5): chosen on tuning seeds 100/101 and six tuning references that are neither
  # the paper's five nor the generalization suite (eval/ablation_mppi.py); on the evaluation
  # seeds it takes the suite's worst ratio from 2.26 to 1.15 and leaves slow references as
  # they were (README "Adaptive search"). ~5% more time per step.
  feedforward: mixture
  feedforward_iterations: 2
  compile: true               # ~1.1 ms per step, B = 1, one CPU thread (docs/results_tuned.md)

mpc:
  horizon: 10                 # same horizon, cost and model as the MPPI: a fair comparison
  optimizer: lbfgs
  compile: true               # same numbers as eager (to rounding), several times faster

estimator:
  # A larger floor on the estimator's process noise lets the estimate follow the identifier's
  # correlated model error sooner (measured worst ratio 1.157 -> 1.126 on seed 0,
  # 1.188 -> 1.169 on seed 1; 3e-3 lies between).
  process_noise_min: 0.01
  innovation_decay: 0.95

experiment:
  num_points: 200
  repeats: 5
  # Evaluation protocol (docs/method.md §9): settings are chosen on the tuning seeds and the
  # library's tuning suite (tune_*: neither the paper's five nor the generalization suite);
  # they are reported on seeds 2 and 3 and on the two report sets, never used to tune.
  # eval/tune.py optimises over exactly these tuning references and seeds.
  seeds: [2, 3]
  tuning_seeds: [0, 1]
  tuning_references: [tune_lissajous_3cycle, tune_random_smooth_s7, tune_pentagon_sharp,
                      tune_hold_move, tune_ellipse_slow, tune_spiral_slow]
  start: reference
  timing_episodes: 1           # one timed episode (B = 1, one thread) per reference, all
                               # of its 200 steps
  timing_threads: 1
  controllers:
    # Starts from the state estimate of docs/method.md §7 and sees the next H reference points.
    - {name: MPPI, type: mppi, feedback: estimate, target: preview}
    # The same problem (model, cost, horizon, estimate, preview) solved by L-BFGS.
    - {name: MPC, type: mpc, feedback: estimate, target: preview}
