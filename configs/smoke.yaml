# A few seconds: two short references, two repeats, every controller kind once.
name: smoke
rbf: {init: pretrained}
kalman: {preset: default}
mppi: {num_samples: 64, horizon: 10, adaptive_temperature: true, sampling: gaussian,
       noise_std: 0.02, compile: false}
mpc: {horizon: 10, max_iterations: 10, compile: false}
experiment:
  references: [horizontal_oval, star]
  num_points: 30
  repeats: 2
  timing_episodes: 1
  controllers:
    - {name: MPPI, type: mppi, feedback: estimate, target: preview}
    - {name: MPC, type: mpc, feedback: estimate, target: preview}
