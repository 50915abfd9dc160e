# @package sim.locomotion
# Locomotion preset 'go1_walking': the MuJoCo walking Go1 (results/physics/walking_tracking.json).
# blct.model.locomotion.PRESETS['go1_walking']: values, units and sources in blct/model/locomotion.py
# (tests/test_locomotion.py checks this file against it). Select with locomotion=go1_walking.
tau: [0.30, 0.15, 0.08]
accel_max: [0.75, 2.0]
noise: [0.083, 0.073, 0.194]
drift: [0.022, 0.012, 0.024]
drift_tau: 2.0
bias: [0.063, 0.004, 0.009]
yaw_scale_error: 0.02
sway: 0.052
sway_freq: 2.5
randomize: 0.0
