# Reacher-v5 + a_1^2 + a_2^2 <= 0.05 (closed-form ball projection, bilevel.BallLayer)
name: r_l2
