"""What SOLVED requires: the scale-free KKT certificate on the original data, the NNLS repair
of multipliers at over-determined vertices, and the convexity test of Q."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from bilevel._numba import AVAILABLE
from bilevel.qp._ops import _mtv, _mv, _numpy
from bilevel.qp.problem import QP

if TYPE_CHECKING:
    from bilevel.qp.solution import NativeSolution

# Relative tolerance of the final KKT certificate (:func:`certify`) that SOLVED requires.
CERTIFY_TOL = 1e-8


def certify(qp: QP, z: Tensor, lam: Tensor, nu: Tensor | None, violated: Tensor,
            tol: float, zscale: Tensor | float = 1.0) -> Tensor:
    """Scale-free KKT certificate per instance, (B,) bool: what SOLVED requires.

    Every residual is compared with the magnitudes of the terms it sums, plus the same
    terms at ``zscale`` (the instance's natural size of z: 1 after :class:`Scaling`), so
    the verdict does not change when a row, the objective or the variables are rescaled,
    and a solution at z = 0 is judged by the problem's scale rather than by rounding
    noise: row j ``g_j·z − h_j ≤ tol (Σ|g_ji z_i| + |h_j| + ‖g_j‖∞ zscale)`` (equalities
    alike), λ ≥ 0, stationarity ``‖Qz + q + Gᵀλ + Aᵀν‖∞ ≤ tol · max(|Q||z|, |q|, |G|ᵀλ,
    |A|ᵀ|ν|, ‖Q‖∞ zscale)``, and a row whose multiplier matters to stationarity is tight
    to its row tolerance. Rows an elastic solution carries as violated are exempt (such
    an instance is RELAXED, never SOLVED).
    """
    return _certify(qp, z, lam, nu, violated, tol, zscale)[0]


def _certify(qp: QP, z: Tensor, lam: Tensor, nu: Tensor | None, violated: Tensor,
             tol: float, zscale: Tensor | float = 1.0) -> tuple[Tensor, Tensor | None]:
    """:func:`certify`, and where the compiled kernel ran (CPU, float64, no equality
    rows) also the residuals QPInfo reports and the worst row violation relative to the
    row's own terms, (B, 3) (see :func:`bilevel.qp.certify_kernels.certify_batch`); else
    None."""
    Q, q, G, h, A, b = qp.Q, qp.q, qp.G, qp.h, qp.A, qp.b
    zs = torch.as_tensor(zscale, dtype=z.dtype, device=z.device).expand(z.shape[0])
    if (AVAILABLE and A is None and z.device.type == "cpu"
            and z.dtype == torch.float64 and z.shape[0] > 0):
        from bilevel.qp import certify_kernels

        B = z.shape[0]
        ok_np, res_np = np.empty(B, dtype=np.bool_), np.empty((B, 3))
        Qn = _numpy(Q[:1]) if B > 1 and Q.stride(0) == 0 else _numpy(Q)
        certify_kernels.certify_batch(Qn, _numpy(q), _numpy(G), _numpy(h), _numpy(z),
                                      _numpy(lam), violated.numpy(), tol, _numpy(zs), ok_np, res_np)
        return torch.from_numpy(ok_np), torch.from_numpy(res_np)
    az = z.abs()
    Qa = Q.abs()
    r = _mv(Q, z) + q
    dscale = torch.maximum(_mv(Qa, az).amax(-1), q.abs().amax(-1))
    dscale = torch.maximum(dscale, Qa.flatten(1).amax(-1) * zs)
    ok = torch.isfinite(z).all(-1)
    if G.shape[1]:
        Ga = G.abs()
        gmax = Ga.amax(-1)
        row_scale = _mv(Ga, az) + h.abs() + gmax * zs[:, None]
        gap = _mv(G, z) - h
        ok = ok & (violated | (gap <= tol * row_scale)).all(-1) & (lam >= 0).all(-1)
        r = r + _mtv(G, lam)
        dscale = torch.maximum(dscale, _mtv(Ga, lam.abs()).amax(-1))
    if A is not None:
        assert b is not None and nu is not None  # equality rows have b and multipliers
        Aa = A.abs()
        eq_scale = _mv(Aa, az) + b.abs() + Aa.amax(-1) * zs[:, None]
        ok = ok & ((_mv(A, z) - b).abs() <= tol * eq_scale).all(-1)
        r = r + _mtv(A, nu)
        dscale = torch.maximum(dscale, _mtv(Aa, nu.abs()).amax(-1))
    ok = ok & (r.abs().amax(-1) <= tol * dscale)
    if G.shape[1]:
        matters = lam * gmax > tol * dscale[:, None]
        loose = -gap > tol * row_scale
        ok = ok & ~(matters & loose & ~violated).any(-1)
    return ok, None


def _row_norm(x: Tensor) -> Tensor:
    """‖x‖₂ over the last dim without overflow (rows beyond 1e154 square to inf): the
    largest |entry| times the norm of the row divided by it (inf for a row holding an inf,
    NaN for one holding a NaN)."""
    big = x.abs().amax(-1, keepdim=True)
    safe = torch.where(big > 0, big, torch.ones_like(big))
    norm = torch.linalg.vector_norm(x / safe, dim=-1) * big.squeeze(-1)
    return torch.where(torch.isinf(big.squeeze(-1)), big.squeeze(-1), norm)  # an inf: inf


def residuals(qp: QP, z: Tensor, lam: Tensor, nu: Tensor | None) -> tuple[Tensor, Tensor]:
    """The residuals :class:`~bilevel.info.QPInfo` reports for a returned point, (B,) each,
    whatever the instance's status.

    ``primal``: the largest Euclidean distance of z from a constraint's set, in z's units:
    ``max_j (g_j·z − h_j)₊ / ‖g_j‖₂`` over every inequality row (those an elastic solution
    carries as violated included) and ``|a_k·z − b_k| / ‖a_k‖₂`` over the equality rows;
    a zero row that is violated (0 ≤ h_j < 0) is infinitely far. Why per row norm: the
    absolute violation of a row scaled by 1e100 is 1e100 times that of the same row at
    unit scale although z is equally far from it (a residual of 1.8e78 was reported for
    a point 1.8e-22 outside such a row). ``dual``: ``‖Qz + q + Gᵀλ + Aᵀν‖∞`` with the
    returned multipliers (for a RELAXED instance the violated rows carry λ = ρ, so this
    is the stationarity of the elastic problem). NaN or inf data give NaN or inf here;
    nothing is clamped away.
    """
    Q, q, G, h, A, b = qp.Q, qp.q, qp.G, qp.h, qp.A, qp.b
    primal = torch.zeros(z.shape[0], dtype=z.dtype, device=z.device)

    def distance(gap: Tensor, rows: Tensor) -> Tensor:
        d = gap / _row_norm(rows)  # NaN stays NaN, a zero row: ±inf
        return torch.where(gap <= 0, torch.zeros_like(d), d).amax(-1)

    if G.shape[1]:
        primal = torch.maximum(primal, distance(_mv(G, z) - h, G))
    r = _mv(Q, z) + q + _mtv(G, lam)
    if A is not None:
        assert b is not None and nu is not None  # equality rows have b and multipliers
        primal = torch.maximum(primal, distance((_mv(A, z) - b).abs(), A))
        r = r + _mtv(A, nu)
    return primal, r.abs().amax(-1)


def _repair_duals(qp: QP, sol: NativeSolution, idx: Tensor) -> bool:
    """Non-negative least-squares multipliers for solved points whose multipliers fail
    :func:`certify`; updates ``sol`` in place where that makes them pass (in these, the
    scaled units). Returns whether any was repaired.

    Why: at an over-determined vertex (more tight rows than variables) the polished point
    is exact but its multipliers are not unique; the interior point's then miss
    stationarity by ≈ √μ on nearly tight rows. The multipliers of the point are
    ``argmin_{λ_T ≥ 0, ν} ‖Qz + q + G_Tᵀλ_T + Aᵀν‖`` over the rows T tight at z — a
    few tiny NNLS problems (scipy), only for these rare instances.
    """
    from scipy.optimize import nnls

    Q, q, G, h, A = qp.Q[idx], qp.q[idx], qp.G[idx], qp.h[idx], qp.A
    z = sol.z[idx]
    row_scale = _mv(G.abs(), z.abs()) + h.abs() + G.abs().amax(-1)  # zscale 1 (scaled)
    tight = (_mv(G, z) - h >= -CERTIFY_TOL * row_scale) & ~sol.violated[idx]
    g = (_mv(Q, z) + q).cpu().numpy()
    lam = sol.info.duals[idx].clone()
    nu = None if sol.nu is None else sol.nu[idx].clone()
    Gn, Tn = G.cpu().numpy(), tight.cpu().numpy()
    An = None if A is None else A[idx].cpu().numpy()
    for r in range(idx.numel()):
        cols = [Gn[r][Tn[r]].T]
        if An is not None:
            cols += [An[r].T, -An[r].T]
        M = np.concatenate(cols, 1)
        # No tight row and no equality row: the only multipliers are the empty vector.
        # (scipy's nnls must not see an (n, 0) matrix: 1.17 aborts the process on it.)
        x = nnls(M, -g[r], maxiter=50 * (Gn.shape[1] + 1))[0] if M.shape[1] else np.zeros(0)
        k = int(Tn[r].sum())
        full = np.zeros(Gn.shape[1])
        full[Tn[r]] = x[:k]
        lam[r] = torch.from_numpy(full).to(lam)
        if nu is not None:
            assert An is not None
            p = An.shape[1]
            nu[r] = torch.from_numpy(x[k:k + p] - x[k + p:]).to(nu)
    sub = QP.trusted(Q, q, G, h, None if A is None else A[idx],
                     None if qp.b is None else qp.b[idx])
    ok = certify(sub, z, lam, nu, sol.violated[idx], CERTIFY_TOL)
    keep = idx[ok]
    sol.info.duals[keep] = lam[ok]
    if nu is not None:
        assert sol.nu is not None
        sol.nu[keep] = nu[ok]
    return bool(ok.any())


def _convex(Q: Tensor) -> Tensor:
    """(B,) bool: Q is positive semidefinite (to 1e-10 of its largest eigenvalue).

    A Cholesky factorisation settles nearly every instance; eigenvalues only for those it
    rejects (singular or indefinite). Why: for a non-convex Q the interior point can
    still converge — to a KKT point that is not a minimiser — and pass the certificate.
    """
    shared = Q.shape[0] > 1 and Q.stride(0) == 0
    Q1 = Q[:1] if shared else Q
    bad = torch.linalg.cholesky_ex(Q1)[1] != 0
    convex = torch.ones(Q1.shape[0], dtype=torch.bool, device=Q.device)
    if bool(bad.any()):
        ev = torch.linalg.eigvalsh(Q1[bad])
        convex[bad] = ev.amin(-1) >= -1e-10 * ev.abs().amax(-1)
    return convex.expand(Q.shape[0]) if shared else convex
