# A robot closer to the real I²RIS (docs/method.md §10): hysteresis loops of the measured size
# and a pitch that also follows the yaw motor, simulated by the `gmr_hysteresis` plant, with the
# recommended controllers of configs/tuned.yaml on an identifier whose basis sees both DoFs.
#
# Measured on a real I²RIS (docs/method.md §10): yaw ≈ 21 °/rad from its own motor; pitch
# ≈ 13 °/rad from its own motor plus ≈ 8.7 °/rad from the yaw motor; yaw ignores the pitch
# motor; rising and falling branches 3–5° apart; camera jitter 0.25–0.4° at rest.
#
# Bench data: the `bench` section below is i2ris_torch.data.realistic_bench_config() and makes
# the shipped i2ris_torch/data/bench_data_realistic.csv byte for byte:
#
#     python train/make_bench_data.py --config configs/realistic.yaml \
#         --out i2ris_torch/data/bench_data_realistic.csv
#
# Plant: `plant.model: gmr_hysteresis` on `plant.bench_data: realistic` loads the shipped fit
# i2ris_torch/assets/hysteresis/realistic/ (train/fit_hysteresis_plant.py) when its metadata
# records this `gmr` section and the CSV's sha256, else fits it on the CSV at start-up.
# `plant.bench_data: config` would instead generate the data from the `bench` section.
# The identifier (`rbf.coupled: true`) is fitted on the same bench data at start-up.
name: realistic

bench:
  seed: 0
  rate_hz: 10.0
  amplitudes_rad: [3.0, 1.0]
  waveforms: [sine, sawtooth]
  frequencies_hz: [0.05, 0.1]
  cycles: 2.0
  decay: 0.2
  bias: 0.0
  offset_rad: 0.0
  sawtooth_width: 0.5
  bridge_speed_rad_s: 0.5
  camera_noise_std_deg: 0.3     # camera jitter at rest: 0.25–0.4° std
  motor_range_rad: 3.5
  # Pitch motor alone, then yaw alone, then both at unrelated frequencies: encoders
  # uncorrelated (|corr| ≈ 0.06), so the cross term is identifiable.
  excitation: independent
  joint_frequency_ratio: 1.618
  joint_phase_cycles: 0.25
  # q = C p on the play outputs before the envelopes: pitch gets 0.67 x 13 = 8.7 °/rad
  # from the yaw motor; yaw ignores the pitch motor (one-way coupling).
  coupling: [[1.0, 0.67], [0.0, 1.0]]
  pitch:                        # 13 °/rad near the centre; loop 4.0° (hysteresis_width)
    gain_deg_per_rad: 13.0
    saturation_deg: 45.0
    play_rad: 0.11
    play2_rad: 0.29
    stage2_weight: 0.3
    asymmetry: 0.2
    asymmetry_scale_rad: 1.5
    offset_deg: 0.0
    motor_offset_rad: 0.0
    first_direction: up
  yaw:                          # 21 °/rad near the centre; loop 3.9°
    gain_deg_per_rad: 21.0
    saturation_deg: 60.0
    play_rad: 0.07
    play2_rad: 0.175
    stage2_weight: 0.25
    asymmetry: 0.2
    asymmetry_scale_rad: 1.5
    offset_deg: 1.0
    motor_offset_rad: 0.0
    first_direction: down

gmr:
  num_components: 15

plant:
  model: gmr_hysteresis         # GMR of x given the motors' play states (docs/method.md §10)
  bench_data: realistic         # i2ris_torch/data/bench_data_realistic.csv
  disturbance: output           # same disturbances as configs/tuned.yaml
  load_coeff: 0.03
  load_unit: rad

noise:
  process_coeff: 0.02           # Q_k = 0.02 |x_model| (deg^2), as in tuned.yaml
  camera_var: 0.09              # 0.3° camera std: the real robot's 0.25–0.4° at rest

rbf:
  coupled: true                 # each DoF's basis over both DoFs' (x, u): pitch sees the yaw motor
  num_basis: 15
  init: pretrained              # least squares on the realistic bench data (fitted at start-up)

kalman:
  preset: default
  measurement: increment        # z = dx, H = u_d phi_d (unchanged by the coupled basis)

cost:
  state_weight: 0.2
  control_weight: 0.6
  terminal_weight: 17.0

mppi:                           # configs/tuned.yaml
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
  compile: true

mpc:                            # configs/tuned.yaml, but one problem per episode: the coupled
  horizon: 10                   # model's pitch depends on the yaw increment (docs/method.md §10)
  optimizer: lbfgs
  per_dof: false
  compile: true

estimator:
  process_noise_min: 0.01
  innovation_decay: 0.95

experiment:
  references:
    # The paper's five (Fig. 4).
    - horizontal_oval
    - vertical_oval
    - horizontal_infinity
    - vertical_infinity
    - star
    # The generalization suite (i2ris_torch.trajectories.SUITE_NAMES).
    - lissajous_3x2
    - lissajous_fast
    - polygon_square_sharp
    - polygon_hexagon_round
    - polygon_triangle_sharp
    - spiral_out
    - spiral_in
    - offcentre_oval
    - hold_move_steps
    - random_smooth_s1
    - random_smooth_s2
    - large_circle_15deg
  tuning_references: [horizontal_oval, vertical_oval, horizontal_infinity, vertical_infinity,
                      star]
  num_points: 200
  repeats: 5
  seeds: [0, 1]                 # evaluation seeds (tuning seeds 100, 101 stay disjoint)
  start: reference              # at rest on the first point, motor approached from below
  timing_episodes: 1
  timing_threads: 1
  controllers:
    - {name: MPPI, type: mppi, feedback: estimate, target: preview}
    - {name: MPC, type: mpc, feedback: estimate, target: preview}
