"""Random QP generators shared by the QP tests (feasible by construction)."""

from __future__ import annotations

import numpy as np
import torch

from bilevel import QP


def random_qp(
    batch: int, n: int, m: int, p: int = 0, seed: int = 0, dtype=torch.float64,
    active_fraction: float = 0.3,
) -> QP:
    """Feasible QPs with a known feasible point and a controllable share of tight rows.

    A point z0 is drawn; rows are placed so that a fraction are tight at z0 (h = G z0) and
    the rest have slack, and the objective's unconstrained minimiser is pushed outside so
    constraints become active at the optimum.
    """
    g = torch.Generator().manual_seed(seed)
    M = torch.randn(batch, n, n, generator=g, dtype=dtype)
    Q = M @ M.transpose(-1, -2) / n + 0.1 * torch.eye(n, dtype=dtype)
    z0 = torch.randn(batch, n, generator=g, dtype=dtype)
    G = torch.randn(batch, m, n, generator=g, dtype=dtype)
    slack = torch.rand(batch, m, generator=g, dtype=dtype)
    tight = torch.rand(batch, m, generator=g, dtype=dtype) < active_fraction
    slack = torch.where(tight, torch.zeros_like(slack), slack)
    h = (G @ z0.unsqueeze(-1)).squeeze(-1) + slack
    q = 3.0 * torch.randn(batch, n, generator=g, dtype=dtype)
    A = b = None
    if p:
        A = torch.randn(batch, p, n, generator=g, dtype=dtype)
        b = (A @ z0.unsqueeze(-1)).squeeze(-1)
    return QP(Q, q, G, h, A, b)


def clarabel_solve(qp: QP, i: int):
    """Solve instance i with cvxpy + Clarabel, refined on Clarabel's own active set.

    Clarabel alone is accurate to ~1e-7 in z on degenerate instances (flat objective at
    that scale), too loose to check 1e-8. So its tight rows (slack ≤ 1e-8) are taken as
    equalities and the KKT system is solved by numpy least squares — independent of the
    code under test. The refined point is kept only if it stays feasible and no worse.
    Returns (z, duals, status) as numpy.
    """
    import cvxpy as cp

    qp = qp.expanded()
    Q, q, G, h = (x[i].numpy() for x in (qp.Q, qp.q, qp.G, qp.h))
    z = cp.Variable(Q.shape[0])
    cons = [G @ z <= h]
    if qp.A is not None:
        cons.append(qp.A[i].numpy() @ z == qp.b[i].numpy())
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(Q)) + q @ z), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11,
               max_iter=500)
    zc = z.value
    tight = (h - G @ zc) <= 1e-8 * (1 + np.abs(h).max())
    C, d = G[tight], h[tight]
    if qp.A is not None:
        C, d = np.vstack([C, qp.A[i].numpy()]), np.concatenate([d, qp.b[i].numpy()])
    n, k = Q.shape[0], C.shape[0]
    K = np.block([[Q, C.T], [C, np.zeros((k, k))]])
    sol = np.linalg.lstsq(K, np.concatenate([-q, d]), rcond=None)[0]
    zr = sol[:n]

    def f(x):
        return 0.5 * x @ Q @ x + q @ x

    if (G @ zr - h).max() <= 1e-12 * (1 + np.abs(h).max()) and f(zr) <= f(zc) + 1e-12:
        zc = zr
    return zc, cons[0].dual_value, prob.status
