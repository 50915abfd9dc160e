# The DQCT lower level as nonlinear least squares (blct.lower_level_nls), solved by
# theseus-ai through bilevel.NLSLayer — an optional extra: bash scripts/install_theseus.sh.
# Same objective and velocity rows as lower=qp; collision as exact signed-distance hinge
# penalties on the next pose, d(pose after z) >= d_safe, instead of linearised rows.
name: nls
gradient: detached    # policy mode: detached (as BLCT) | straight_through | implicit
backward: implicit    # with gradient=implicit, how theseus differentiates: implicit | unrolled | truncated
backend: theseus
alpha: 1.0            # collision rows d(next) >= d_safe + (1 - alpha)(d_now - d_safe); 1: d(next) >= d_safe
projection_coef: 0.0  # weight of the projection-residual penalty ||z*(mu) - mu||^2
solver:               # bilevel.NLSLayer options
  optimizer: gauss_newton   # gauss_newton (with line search) | levenberg_marquardt
  rho: 1.0e4                # final penalty weight (rows in m/s)
  rho_init: 1.0e2           # penalty continuation start (a weaker start lets iterates tunnel into walls)
  rho_growth: 100.0
  multiplier_updates: 1     # augmented-Lagrangian re-solves at rho
  max_iterations: 20        # per stage
  truncated_steps: 3        # backward=truncated
