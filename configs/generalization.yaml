# Generalization suite: the recommended controller (configs/tuned.yaml) judged on references
# it was never tuned on (docs/method.md §9, evaluation protocol). Every setting of tuned.yaml
# was chosen on the paper's five references (Fig. 4: ovals, infinity signs and a star of
# 5-10°, one cycle in 200 points, 0.3-0.45 °/step); none of the twelve references below was
# used for tuning. They come from parametrized families in i2ris_torch/trajectories.py
# (GENERALIZATION_SUITE): multi-frequency Lissajous curves, rounded and sharp polygons,
# spirals in and out, an off-centre oval, hold-then-move steps, seeded band-limited random
# curves and a 15° circle. At T = 200 they span 0.32-1.36 °/step peak speed (seven at
# >= 0.6 °/step, five at >= 0.9), amplitudes up to 15° and curvatures from a circle's 0.07/deg
# to sharp corners (> 3/deg); `python train/plot_references.py` draws them with their stats
# (docs/generalization_suite.png).
#
# The settings below are tuned.yaml's, unchanged (see the comments there); the noise
# coefficients take their defaults, which are tuned.yaml's values.
name: generalization

gmr:
  num_components: 15

plant:
  disturbance: output
  load_coeff: 0.03
  load_unit: rad

rbf:
  num_basis: 15
  init: pretrained

kalman:
  preset: default
  measurement: increment

cost:
  state_weight: 0.2
  control_weight: 0.6
  terminal_weight: 17.0

mppi:
  # torch.randn's noise, with which this config's documented results were measured. The
  # library default `counter` (docs/method.md §5) computes the noise in the step: the same
  # distribution and statistically the same results, a faster step (README "Benchmarks").
  noise_source: torch
  num_samples: 1024
  horizon: 10
  noise_std: 0.01
  sampling: gaussian
  adaptive_temperature: true
  target_ess_fraction: 0.1
  feedforward: mixture
  feedforward_iterations: 2
  compile: true

mpc:
  horizon: 10
  optimizer: lbfgs
  compile: true

estimator:
  process_noise_min: 0.01
  innovation_decay: 0.95

experiment:
  references:
    - lissajous_3x2           # 3:2, 10° x 8°, one figure: 1.07 °/step
    - lissajous_fast          # 2:3, 12° x 10°, phase 0, one figure: 1.21 °/step
    - polygon_square_sharp    # sharp square, two laps: 0.68 °/step, corners
    - polygon_hexagon_round   # hexagon with half-rounded corners: 0.35 °/step
    - polygon_triangle_sharp  # triangle, nearly sharp corners, 1.5 laps
    - spiral_out              # centre to 12° in three turns
    - spiral_in               # 15° to 3° in two turns
    - offcentre_oval          # the paper's 10° x 5° oval centred at (8°, -6°)
    - hold_move_steps         # six held targets, minimum-jerk moves of 19 steps
    - random_smooth_s1        # band-limited (<= 3 cycles per episode), 12°, seed 1
    - random_smooth_s2        # same, seed 2
    - large_circle_15deg      # 15° circle, one lap
  # Where tuned.yaml's settings were chosen (the run's results.md says so): the paper's five.
  tuning_references: [horizontal_oval, vertical_oval, horizontal_infinity, vertical_infinity,
                      star]
  num_points: 200
  repeats: 5
  seeds: [2, 3]                 # evaluation seeds, as in tuned.yaml
  tuning_seeds: [0, 1]          # the seeds tuned.yaml's settings were chosen on
  start: reference
  timing_episodes: 1
  timing_threads: 1
  controllers:
    - {name: MPPI, type: mppi, feedback: estimate, target: preview}
    - {name: MPC, type: mpc, feedback: estimate, target: preview}
