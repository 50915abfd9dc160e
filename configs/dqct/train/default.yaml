# PPO on the batched simulator. About 2 min for training and evaluation on a quiet 2-core CPU.
total_steps: 800000     # why 800k, measured: docs/results.md
num_envs: 256
num_steps: 32            # steps per env per rollout
update_epochs: 5
num_minibatches: 8
learning_rate: 3.0e-4
gamma: 0.99
gae_lambda: 0.95
clip_coef: 0.2
ent_coef: 0.0
vf_coef: 0.5
max_grad_norm: 0.5
norm_obs: true
norm_reward: true
norm_adv: true           # normalise advantages per minibatch
clip_vloss: true         # clip the value update around the old estimate
target_kl: null          # stop an update early past 1.5 x this KL (null: never)
anneal_lr: true          # decay the learning rate linearly to 0 over total_steps
adam_eps: 1.0e-5
clip_obs: 10.0           # normalised observations are clipped to [-clip_obs, clip_obs]
clip_reward: 10.0        # scaled rewards are clipped to [-clip_reward, clip_reward]
hidden: [128, 128]
init_log_std: -0.5
eval_every: 10            # iterations between validation runs (choose best.pt)
val_instances: 32         # held-out validation maps (not the test set)
checkpoint_every: 10     # iterations between periodic checkpoints
