# @package sim.locomotion
# Locomotion preset 'go1_walking': the MuJoCo walking Go1 (results/physics/walking_tracking.json).
# blct.model.locomotion.PRESETS['go1_walking']: values, units and sources in blct/model/locomotion.py
# (tests/test_locomotion.py checks this file against it). Select with locomotion=go1_walking.
tau: [0.23, 0.16, 0.16]
accel_max: [1.0, 1.5]
noise: [0.127, 0.112, 0.247]
drift: [0.021, 0.018, 0.033]
drift_tau: 2.0
bias: [0.01, 0.01, 0.01]
yaw_scale_error: 0.015
sway: 0.058
sway_freq: 2.5
randomize: 0.0
