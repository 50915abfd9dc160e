# @package sim.locomotion
# Locomotion preset 'go1_rough': a Go1 on rough ground: slower, noisier, more slip.
# blct.model.locomotion.PRESETS['go1_rough']: values, units and sources in blct/model/locomotion.py
# (tests/test_locomotion.py checks this file against it). Select with locomotion=go1_rough.
tau: [0.4, 0.45, 0.4]
accel_max: [1.0, 2.0]
noise: [0.25, 0.25, 0.25]
drift: [0.1, 0.1, 0.1]
drift_tau: 3.0
bias: [0.05, 0.05, 0.05]
yaw_scale_error: 0.1
sway: 0.1
sway_freq: 2.0
randomize: 0.2
