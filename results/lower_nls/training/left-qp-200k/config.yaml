lower:
  name: qp
  gradient: detached
  backend: native
  projection_coef: 0.0
train:
  total_steps: 200000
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
  hidden:
  - 128
  - 128
  init_log_std: -0.5
  eval_every: 10
  val_instances: 32
  checkpoint_every: 10
mode: train
checkpoint: null
resume: null
seed: 0
device: cpu
threads: 1
sim: {}
eval:
  enabled: true
  gif: true
  instances: null
scenario:
  name: left
  pool_size: 256
