# Hopper-v5 + sum_i max(w_i a_i, 0) <= 10 (w = joint velocities, obs[8:11])
name: h_m
