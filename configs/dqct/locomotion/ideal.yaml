# @package sim.locomotion
# Locomotion preset 'ideal': the command, executed exactly (the default).
# blct.model.locomotion.PRESETS['ideal']: values, units and sources in blct/model/locomotion.py
# (tests/test_locomotion.py checks this file against it). Select with locomotion=ideal.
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
