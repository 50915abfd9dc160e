# HalfCheetah-v5 + sum_i |w_i a_i| <= 20 (w = joint velocities, obs[11:17])
name: hc_o
formulation: facets     # facets (2^6 + 12 rows, exact) | auxiliary (12 variables, 25 rows)
