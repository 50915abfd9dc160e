# The DQCT lower level as nonlinear least squares (blct.lower.nls), solved by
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
  rho: 1.0e+8               # final penalty weight (rows in m/s): violations ~ multiplier / rho
  rho_init: 1.0e+2          # penalty continuation 1e2, 1e4, 1e6, 1e8 (a softer start lets iterates tunnel into walls)
  rho_growth: 1.0e+2
  multiplier_updates: 0     # augmented-Lagrangian re-solves at rho (0: plain penalty, gradients consistent)
  max_iterations: 20        # per stage
  truncated_steps: 3        # backward=truncated
