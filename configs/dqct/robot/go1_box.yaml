# @package sim.team
# Robot body 'go1_box' (the default): the Go1 standing, a centred 0.65 x 0.30 m box.
# blct.config.ROBOTS['go1_box'] (tests/test_robot_footprint.py checks this file against it).
# Every consumer of sim.team reads it: the simulator's collision test and clearance, the
# lower level's rows, the planners' footprint, the maps' pre-check, the controller.
robot_length: 0.65
robot_width: 0.3
