model:
  kind: metric
  metric: l1linf
  n_freq: 128
  sigma: 1.0
  truncate: 2.0
  width: 128
  blocks: 2
  latent: 256
  scale: 0.2
  point_cloud: false
  tokens: 64
  token_dim: 128
  heads: 4
  seed: 0
loss:
  eikonal: true
  td: true
  normal: true
  causality: true
  w_eikonal: 0.01
  w_td: 0.001
  w_normal: 0.001
  lambda_c: 0.5
  td_step: 0.02
  viscosity: 0.0
  normal_offset: 1.001
speed:
  d_min: null
  d_max: null
  reshape_a: 1.025
  safety_margin: 0.0
samples:
  n_pairs: 100000
  near_fraction: 0.5
  goal_radius: null
  seed: 0
  cache_dir: null
train:
  epochs: 600
  batch_size: 2000
  steps_per_epoch: 5
  lr: 0.004
  lr_schedule: cosine
  lr_final_ratio: 0.05
  weight_decay: 0.1
  normalise_loss: true
  rollback: true
  rollback_ratio: 1.2
  rollback_keep: 5
  device: cpu
  threads: 1
  seed: 0
  eval_every: 25
  eval_grid: 64
  target_rel_error: null
  time_budget_s: null
