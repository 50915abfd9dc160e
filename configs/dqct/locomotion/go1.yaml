# @package sim.locomotion
# Locomotion preset 'go1': a Go1 under a trot controller on flat ground.
# blct.model.locomotion.PRESETS['go1']: values, units and sources in blct/model/locomotion.py
# (tests/test_locomotion.py checks this file against it). Select with locomotion=go1.
tau: [0.25, 0.3, 0.25]
accel_max: [2.0, 4.0]
noise: [0.125, 0.125, 0.125]
drift: [0.05, 0.05, 0.05]
drift_tau: 2.0
bias: [0.03, 0.03, 0.03]
yaw_scale_error: 0.05
sway: 0.05
sway_freq: 2.0
randomize: 0.2
