# Action-constrained RL (issue 13): python examples/acrl.py task=hc_o mode=implicit seed=0
defaults:
  - task: hc_o
  - _self_

mode: detached          # none | detached | straight_through | implicit | implicit_penalty
algo: ppo               # ppo (settings: train) | sac (settings: sac, sac_hidden; no implicit_penalty)
projection_coef: 0.1    # weight of ||z*(mu) - mu||^2 in mode implicit_penalty (untuned)
seed: 0
threads: 1
progress: true
total_steps: 50000
num_envs: 4
hidden: [64, 64]
init_log_std: 0.0       # CleanRL's ppo_continuous_action (std 1)

eval:
  every: 5000           # deterministic evaluation every 5k steps (Kasaura et al.)
  episodes: 5           # n_eval_episodes of their EvalCallback
  seed: 100003
  bench_actions: 200    # (state, action) pairs for the per-action cvxpy comparison; 0 = off
  cvxpy_solver: CLARABEL

train:                  # PPOConfig fields (CleanRL defaults, 2048 steps per rollout)
  num_steps: 512
  num_minibatches: 32
  update_epochs: 10
  learning_rate: 3.0e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_coef: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5

sac:                    # SACConfig fields (algo=sac; CleanRL's sac_continuous_action)
  buffer_size: 1000000
  batch_size: 256
  learning_starts: 5000
  train_freq: 1
  gradient_steps: 1
  policy_frequency: 2
  target_frequency: 1
  gamma: 0.99
  tau: 0.005
  actor_lr: 3.0e-4
  critic_lr: 1.0e-3
  alpha: 0.2
  autotune: true
  alpha_lr: 1.0e-3
sac_hidden: [256, 256]  # actor and twin critics of algo=sac
log_every: 1000         # algo=sac: environment steps per metrics.csv row

hydra:
  run:
    dir: runs/acrl/${task.name}/${mode}/seed${seed}_${now:%Y%m%d-%H%M%S}
  job:
    chdir: false
