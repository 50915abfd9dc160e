"""Active-set polish of the interior-point path: the binding-set KKT solve, kept where its
point is certified (three rounds of binding-set guesses)."""

from __future__ import annotations

import torch
from torch import Tensor

from bilevel.info import FAILED
from bilevel.qp._ops import _mtv, _mv
from bilevel.qp.kkt import KKTFactor, _binding_solve, binding_kkt
from bilevel.qp.options import NativeOptions


def _polish(
    Q: Tensor, q: Tensor, G: Tensor, h: Tensor, A: Tensor | None, b: Tensor | None,
    z: Tensor, lam: Tensor, nu: Tensor | None, active: Tensor, violated: Tensor,
    rho: Tensor, status: Tensor, tol: float, delta: float, opt: NativeOptions,
    strong: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor | None, Tensor, Tensor, KKTFactor | None]:
    """Solve the binding-set KKT system and keep its point where it is certified.

    Round 1 uses the interior point's binding guess; where its point is infeasible or has
    negative multipliers, round 2 drops the negative-multiplier rows and adds the
    violated ones; round 3 (where both failed) tries the clearly binding rows only
    (``strong``: λ > 100 s at the interior point's iterate) and subsets of an
    over-determined round-1 guess — round 1's guess can hold a nearly degenerate row that
    over-determines the point (with the equality rows), and round 2 then drops rows on
    the strength of that singular system's multipliers.
    A point is accepted when it is feasible (all rows but the elastic ones)
    with non-negative multipliers. For degenerate binding sets (more binding rows than
    the point needs) the multipliers are not unique and the minimum-norm ones can be
    negative: round 1's point is then kept if it is no worse than the interior-point
    iterate, with the interior point's λ. Otherwise the interior-point iterate is kept.
    Returns z, λ (B, m), ν, the accepted mask, the final binding set and, when it is
    still valid, round 1's KKT factorisation (else the backward pass builds it).
    """
    B, m, n = G.shape
    fixed = violated.to(G.dtype) * rho
    q_eff = q + _mtv(G, fixed)
    usable = status != FAILED
    if m == 0:
        factor = binding_kkt(Q, G, A, active, delta)
        zp, nup, mup = _binding_solve(factor, q_eff, h, b, opt.refine_steps)
        return zp, lam, nup, usable & torch.isfinite(zp).all(-1), active, factor
    scale = 1.0 + torch.maximum(h.abs().amax(-1), q.abs().amax(-1))
    relaxed = violated.any(-1)
    cap = torch.where(relaxed[:, None], rho, float("inf"))

    def attempt(binding: Tensor, idx: Tensor | None = None):
        """Binding-set solve and its certificate, on the whole batch or a subset."""
        def pick(x: Tensor) -> Tensor:
            return x if idx is None else x[idx]

        def pick_opt(x: Tensor | None) -> Tensor | None:
            return None if x is None else pick(x)

        Qs, Gs, As, hs, bs, qs = pick(Q), pick(G), pick_opt(A), pick(h), pick_opt(b), pick(q_eff)
        viol, sc = pick(violated), pick(scale)
        factor = binding_kkt(Qs, Gs, As, binding, delta)
        zp, nup, mup = _binding_solve(factor, qs, hs, bs, opt.refine_steps)
        slack = _mv(Gs, zp) - hs
        worst = torch.where(viol, torch.zeros_like(slack), slack).amax(-1)
        if As is not None:
            assert bs is not None
            worst = torch.maximum(worst, (_mv(As, zp) - bs).abs().amax(-1))
        feas = (worst <= 10 * tol * sc) & torch.isfinite(zp).all(-1) & pick(usable)
        # Elastic instances: rows carried at the fixed multiplier ρ must stay violated.
        feas = feas & torch.where(viol, slack > 0, torch.ones_like(viol)).all(-1)
        lam_full = torch.zeros_like(slack).scatter_add(1, factor.idx, mup * factor.mask)
        dual = lam_full.amin(-1) >= -10 * tol * sc
        # ... and their binding rows' multipliers may not exceed ρ (else t > 0 pays).
        dual = dual & (lam_full <= pick(cap) * (1 + 1e-9) + 10 * tol * sc[:, None]).all(-1)
        return zp, nup, lam_full, slack, feas, dual, factor

    zp1, nu1, lam1, slack1, feas1, dual1, factor1 = attempt(active)
    acc1 = feas1 & dual1
    active2 = (active & (lam1 >= 0)) | (~active & ~violated & (slack1 > 10 * tol * scale[:, None]))
    active2 = torch.where(acc1[:, None], active, active2)
    zp2, lam2, acc2 = zp1, lam1, torch.zeros_like(acc1)
    nu2 = nu1
    def f(x: Tensor) -> Tensor:
        return 0.5 * (x * _mv(Q, x)).sum(-1) + (q_eff * x).sum(-1)

    # The interior-point iterate may be slightly infeasible; its Lagrangian terms bound
    # how much lower than the optimum its objective can be. (A sanity check against a
    # wrong binding guess; the certificate in _solve_interior_point has the last word.)
    lag = (lam * (_mv(G, z) - h)).sum(-1).abs()
    if A is not None and nu is not None and b is not None:
        lag = lag + (nu * (_mv(A, z) - b)).sum(-1).abs()
    no_worse = f(zp1) <= f(z) + lag + tol * (1.0 + f(z).abs())
    if not bool(acc1.all()):  # usually the interior point's guess is right everywhere
        idx = (~acc1).nonzero().squeeze(-1)
        zs, nus, lams, _, feas_s, dual_s, _ = attempt(active2[idx], idx)
        zp2, lam2, acc2 = zp1.index_copy(0, idx, zs), lam1.index_copy(0, idx, lams), (
            acc2.index_copy(0, idx, feas_s & dual_s))
        if nu1 is not None:
            nu2 = nu1.index_copy(0, idx, nus)
        # Round 3, several candidates per instance in one batched solve: the clearly
        # binding rows only (λ > 100 s); where round 1 has more rows than the point has
        # free dimensions (over-determined: unless exactly consistent its KKT system says
        # nothing about the multipliers), its n − p rows with the largest λ and, for up
        # to two rows too many, each of its rows left out in turn. (Not where round 1's
        # point is feasible and no worse: it is kept below, its multipliers repaired if
        # need be.) Any candidate that passes is the solution (Q ≻ 0).
        free = n - (0 if A is None else A.shape[1])
        need = ~acc1 & ~acc2 & ~(feas1 & no_worse)
        count = active.sum(-1)
        over = need & (count > free)
        cand_idx, cand_bind = [], []

        def add(mask: Tensor, rows: Tensor) -> None:
            rows = rows & (mask != active).any(-1) & (mask != active2).any(-1)
            cand_idx.append(rows.nonzero().squeeze(-1))
            cand_bind.append(mask[rows])

        add(active if strong is None else strong, need)
        if free > 0 and bool(over.any()):
            top = torch.zeros_like(active).scatter_(
                1, torch.where(active, lam, -1.0).topk(free, -1).indices, True) & active
            add(top, over)
            pairs = (active & (over & (count <= free + 2))[:, None]).nonzero()
            if pairs.numel():
                drop = active[pairs[:, 0]].clone()
                drop[torch.arange(pairs.shape[0], device=drop.device), pairs[:, 1]] = False
                cand_idx.append(pairs[:, 0])
                cand_bind.append(drop)
        idx = torch.cat(cand_idx)
        if idx.numel():
            bind = torch.cat(cand_bind)
            zs, nus, lams, _, feas_s, dual_s, _ = attempt(bind, idx)
            ok3 = feas_s & dual_s
            order = torch.arange(idx.numel(), 0, -1, device=idx.device)
            best = torch.full((B,), -1, dtype=torch.long, device=idx.device)
            best = best.scatter_reduce(0, idx, torch.where(ok3, order, -1), "amax")
            win = best >= 0
            pos = idx.numel() - best[win]
            keep = win.nonzero().squeeze(-1)
            zp2, lam2 = zp2.index_copy(0, keep, zs[pos]), lam2.index_copy(0, keep, lams[pos])
            active2 = active2.index_copy(0, keep, bind[pos])
            acc2 = acc2 | win
            if nu2 is not None:
                nu2 = nu2.index_copy(0, keep, nus[pos])

    acc3 = ~acc1 & ~acc2 & feas1 & no_worse
    if not opt.polish:
        acc1 = acc2 = acc3 = torch.zeros_like(acc1)
    lam_ipm_bind = torch.where(active, lam, torch.zeros_like(lam))
    c1, c2, c3 = acc1[:, None], acc2[:, None], acc3[:, None]
    z = torch.where(c1 | c3, zp1, torch.where(c2, zp2, z))
    lam = torch.where(c1, lam1.clamp_min(0), torch.where(
        c2, lam2.clamp_min(0), torch.where(c3, lam_ipm_bind, lam))) + torch.where(
        c1 | c2 | c3, fixed, torch.zeros_like(fixed))
    if A is not None:
        assert nu is not None and nu1 is not None and nu2 is not None
        nu = torch.where(c1, nu1, torch.where(c2, nu2, nu))
    final = torch.where(c2, active2, active)
    # Round 1's factorisation is the final one unless round 2 changed a binding set.
    reuse = factor1 if not bool(acc2.any()) else None
    return z, lam, nu, acc1 | acc2 | acc3, final, reuse
