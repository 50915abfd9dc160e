lower:
  name: qp
  gradient: detached
  backend: native
  projection_coef: 0.1
train:
  total_steps: 800000
  num_envs: 256
  num_steps: 32
  update_epochs: 5
  num_minibatches: 8
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  clip_coef: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  norm_obs: true
  norm_reward: true
  norm_adv: true
  clip_vloss: true
  target_kl: null
  anneal_lr: true
  adam_eps: 1.0e-05
  clip_obs: 10.0
  clip_reward: 10.0
  hidden:
  - 128
  - 128
  init_log_std: -0.5
  eval_every: 10
  val_instances: 32
  checkpoint_every: 10
sim:
  dt: 0.1
  time_limit: 30.0
  goal_tolerance: 0.2
  tracking_tau: 0.0
  tracking_noise: 0.0
  ray_range: 3.0
  payload_rays: 16
  robot_rays: 8
  team:
    link_length: 1.1
    payload_length: 1.143
    payload_width: 0.102
    robot_length: 0.65
    robot_width: 0.3
    vx_max: 0.8
    vy_max: 0.4
    omega_max: 1.0
  lower:
    alpha: 0.5
    d_safe: 0.05
    yaw_weight: 10.0
    walls_per_body: 2
    omega_payload_max: 1.0
    predict_lag: true
    tube: 1.0
    brake: false
    lag_rate: true
    lag_objective: false
  reward:
    time_penalty: 0.02
    progress: 10.0
    forward_motion: 0.02
    success_bonus: 10.0
    collision_penalty: 10.0
  locomotion:
    tau:
    - 0.25
    - 0.3
    - 0.25
    accel_max:
    - 2.0
    - 4.0
    noise:
    - 0.125
    - 0.125
    - 0.125
    drift:
    - 0.05
    - 0.05
    - 0.05
    drift_tau: 2.0
    bias:
    - 0.03
    - 0.03
    - 0.03
    yaw_scale_error: 0.05
    sway: 0.05
    sway_freq: 2.0
    randomize: 0.2
mode: train
checkpoint: null
resume: null
resume_force: false
seed: 0
device: cpu
threads: 1
eval:
  enabled: true
  gif: true
  instances: null
  worlds:
  - ideal
  - go1
  splits:
  - standard
  - hard
  noise_seeds: 3
scenario:
  name: left
  pool_size: 256
  hard_fraction: 0.3
