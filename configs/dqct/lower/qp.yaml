# The DQCT lower level: each command is projected onto the anisotropic velocity limits
# and the collision constraints by a QP (blct.lower.qp).
name: qp
gradient: detached   # detached (the paper's BLCT) | straight_through | implicit
backend: native      # native | cvxpylayers (reference, slow)
projection_coef: 0.1 # weight of the projection-residual penalty ||z*(mu) - mu||^2 (pulls the
                     # policy's command into the feasible set; measured in docs/robustness.md)
