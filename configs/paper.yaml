# Honest reproduction of the paper (docs/method.md §8): the paper's parameters and presets everywhere,
# in the units docs/method.md §1-§5 fix (x in deg, u = motor increment in rad). Whatever these numbers
# give is reported, failures included (see README "What the paper's settings give").
name: paper

gmr:
  num_components: 15          # K = 15 (paper §II)

plant:
  disturbance: output         # the paper's literal model: x_k comes from the GMM-GMR model
  load_coeff: 0.03            # load 0.03 x sin(10 x), sine in radians (docs/method.md §2)
  load_frequency: 10.0
  load_unit: rad

noise:                        # one noise model: plant, identifier's Kalman R and estimator
  process_coeff: 0.02         # Q_k = 0.02 |x_model| (a variance, deg^2; paper Sec. III)
  camera_var: 0.01            # camera noise variance r (deg^2)

rbf:
  num_basis: 10               # N = 10
  init: random                # w0 ~ N(0, I) (paper §III)

kalman:
  preset: paper               # P0 = I, Q' = 0.07 I, R' = 0.1
  measurement: ratio          # z = (x[k+1] - x[k]) / u[k], H = phi (paper eq. z_phi_nu)

cost:
  state_weight: 0.2           # Q
  control_weight: 0.6         # R
  terminal_weight: 17.0       # Q_H

mppi:
  # torch.randn's noise, with which this config's documented results were measured. The
  # library default `counter` (docs/method.md §5) computes the noise in the step: the same
  # distribution and statistically the same results, a faster step (README "Benchmarks").
  noise_source: torch
  num_samples: 20             # M
  horizon: 20                 # H
  temperature: 0.01           # lambda
  noise_std: 0.005            # sigma_u
  sampling: random_walk       # Algorithm 1: u_k = u_{k-1} + sigma_u N(0, 1)
  adaptive_temperature: false

mpc:
  horizon: 20
  optimizer: lbfgs
  compile: true               # same numbers as eager (to rounding), ~5x faster per step

experiment:
  num_points: 200             # T = 200
  repeats: 5                  # each reference tracked 5 times
  seeds: [0]
  start: reference
  # The paper's table times one episode on one CPU thread: one timed episode per reference
  # and controller, all of its 200 steps.
  timing_episodes: 1
  timing_threads: 1
  controllers:
    # The paper's MPPI feeds back the measured state.
    - {name: MPPI, type: mppi, feedback: measurement, target: hold}
    # Same MPPI starting from the state estimate of docs/method.md §7: what the estimate buys.
    - {name: MPPI+estimate, type: mppi, feedback: estimate, target: hold}
    # The paper's "conventional MPC": same cost, horizon and adaptive identifier.
    - {name: MPC, type: mpc, feedback: measurement, target: hold}
