# blct.config.SimParams, every field but the robot box (tests/test_run_config.py checks this
# file against the dataclass; regenerate it from SimParams().to_dict()). The robot box,
# sim.team.robot_length / robot_width, is the config group configs/dqct/robot (robot=go1_box,
# the default; robot=go1_trot the trotting Go1's swept extent). Override any field on the
# command line, e.g. sim.reward.progress=5 sim.locomotion.tau=[0.3,0.3,0.3] (no + needed). The
# locomotion model's presets are the config group configs/dqct/locomotion (locomotion=go1,
# the default); sim.locomotion below is the ideal one. The plain tracking model
# (sim.tracking_tau, sim.tracking_noise) goes with locomotion=ideal.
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
  vx_max: 0.8
  vy_max: 0.4
  omega_max: 1.0
lower:
  alpha: 0.5
  d_safe: 0.05
  yaw_weight: 10.0    # eps, robots' yaw-rate tracking weight (large: the QP slows, not spins)
  walls_per_body: 2
  omega_payload_max: 1.0
  predict_lag: true   # barrier rows for the executed (lagged) velocity (blct.lower.robust)
  tube: 1.0           # noise tube k: keep d_safe + k·Δt·σ_v from walls (blct.lower.robust)
  brake: false        # cap approach speeds at the braking distance of the preset's accel. limit
  lag_rate: true      # cap alpha at the preset's per-step lag response 1 - exp(-dt/tau) (blct.lower.robust)
  rate_rows: false    # command-rate rows + braking-aware barrier rows; needs walls_per_body >= 6 (blct.lower.robust)
  rate_barrier: stopping  # with rate_rows: stopping (per-row stopping-distance cap) | proportional (alpha <= dt/N_max)
  stop_share: 0.5     # stopping barrier: the share of the rate limit it plans to brake with (the rest absorbs noise)
  rate_linear: 0.0    # rate rows' linear limit (m/s^2); 0: the preset's locomotion.accel_max
  rate_yaw: 0.0       # rate rows' yaw limit (rad/s^2); 0: the preset's locomotion.accel_max
reward:
  time_penalty: 0.02
  progress: 10.0
  forward_motion: 0.02
  success_bonus: 10.0
  collision_penalty: 10.0
locomotion:
  tau: [0.0, 0.0, 0.0]
  accel_max: [0.0, 0.0]
  noise: [0.0, 0.0, 0.0]
  drift: [0.0, 0.0, 0.0]
  drift_tau: 0.0
  bias: [0.0, 0.0, 0.0]
  yaw_scale_error: 0.0
  sway: 0.0
  sway_freq: 0.0
  randomize: 0.0
