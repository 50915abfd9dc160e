# @package sim.team
# Robot body 'go1_trot': the swept extent of the trotting Go1 in the MuJoCo walking world,
# twice the p99 of its collision geoms' reach from the trunk in its heading frame (feet,
# legs, trunk sway), rounded up to the centimetre: reach ahead / behind / left / right p99
# 0.318 / 0.409 / 0.219 / 0.219 m (26 points of the velocity box held 5 s each + 3 random
# 60 s command sequences; `python bench/go1_walking_footprint.py --measure`,
# results/physics/go1_footprint.json, docs/physics.md). blct.config.ROBOTS['go1_trot']
# (tests/test_robot_footprint.py checks this file against it). Select with robot=go1_trot.
robot_length: 0.82
robot_width: 0.44
