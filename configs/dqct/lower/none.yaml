# No lower level: the plain-RL baseline. Commands are only saturated to the robots'
# velocity limits by the simulator; nothing keeps the team off the walls.
name: none
gradient: none
backend: native
projection_coef: 0.0
