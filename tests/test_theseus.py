"""The theseus backend (``bilevel.NLSLayer``) and the DQCT nonlinear lower level.

theseus-ai is an optional extra (``bash scripts/install_theseus.sh``): without it this
module is skipped; ``tests/test_theseus_optional.py`` checks the message its absence gives.

(a) on QPs whose constraints are inactive at the optimum the penalised least-squares
solve is the QP's solution: it must equal the native backend's, and so must its
gradients in every differentiating mode; (b) with active constraints its gradients are
those of the penalised problem, checked by finite differences; the augmented Lagrangian
recovers the constrained solution; (c) the DQCT lower level with exact signed distances
equals the QP lower level away from walls and keeps the next pose d ≥ d_safe near them.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

pytest.importorskip("theseus")

from bilevel import (  # noqa: E402
    FAILED,
    QP,
    RELAXED,
    SOLVED,
    BilevelPolicy,
    NLSLayer,
    NLSProblem,
    QPLayer,
)
from blct.config import LowerParams, SimParams  # noqa: E402
from blct.envs.pools import make_pool  # noqa: E402
from blct.experiments.build import build_lower  # noqa: E402
from blct.lower.nls import DQCTNLSLowerLevel, next_pose_distances  # noqa: E402
from blct.lower.qp import DQCTLowerLevel, constraint_rows  # noqa: E402
from blct.model.geometry import box_box_distance  # noqa: E402
from blct.sim.simulator import DQCTSim  # noqa: E402

torch.set_num_threads(1)
F64 = torch.float64
NLS_CONFIG = OmegaConf.to_container(OmegaConf.load(
    Path(__file__).resolve().parent.parent / "configs" / "dqct" / "lower" / "nls.yaml"))


def random_qp(batch: int, n: int = 5, m: int = 12, seed: int = 0, margin: float | None = 0.5):
    """Random strictly convex QPs; with ``margin`` every row is that far from binding at
    the unconstrained minimiser (so no constraint is active), else random ``h > 0``."""
    g = torch.Generator().manual_seed(seed)
    M = torch.randn(batch, n, n, generator=g, dtype=F64)
    Q = M @ M.transpose(1, 2) + 0.5 * torch.eye(n, dtype=F64)
    q = torch.randn(batch, n, generator=g, dtype=F64)
    G = torch.randn(batch, m, n, generator=g, dtype=F64)
    if margin is None:
        h = 0.05 + 0.3 * torch.rand(batch, m, generator=g, dtype=F64)
    else:
        free = torch.linalg.solve(Q, -q.unsqueeze(-1)).squeeze(-1)
        h = (G @ free.unsqueeze(-1)).squeeze(-1) + margin + torch.rand(batch, m, generator=g,
                                                                       dtype=F64)
    return Q, q, G, h


# ============================================================== (a) agreement with native
@pytest.mark.parametrize("optimizer", ["gauss_newton", "levenberg_marquardt"])
def test_equals_native_qp_without_active_constraints(optimizer):
    qp = QP(*random_qp(64))
    z_ref, _ = QPLayer("native", "detached")(qp)
    z, info = NLSLayer(optimizer, "detached")(qp)
    assert (z - z_ref).abs().max() < 1e-6
    assert bool((info.status == SOLVED).all()), info.counts()
    assert not bool(info.active.any()) and float(info.duals.abs().max()) == 0.0
    assert float(info.primal_residual.max()) == 0.0 and float(info.dual_residual.max()) < 1e-8
    assert torch.allclose(info.cost, qp.objective(z) + 0.5 * (torch.linalg.solve_triangular(
        torch.linalg.cholesky(qp.Q), qp.q.unsqueeze(-1), upper=False).squeeze(-1) ** 2).sum(-1))
    # float32 problems are solved in float64 and handed back in float32
    z32, _ = NLSLayer(optimizer, "detached")(QP(*(x.float() for x in random_qp(64))))
    assert z32.dtype == torch.float32 and (z32.double() - z_ref).abs().max() < 1e-5


@pytest.mark.parametrize("gradient", ["implicit", "unrolled", "truncated"])
def test_gradients_equal_native_without_active_constraints(gradient):
    Q, q, G, h = random_qp(32, seed=1)
    w = torch.randn(32, 5, generator=torch.Generator().manual_seed(2), dtype=F64)
    grads = []
    for layer in (QPLayer("native", "implicit"), NLSLayer("gauss_newton", gradient)):
        Qv, qv = Q.clone().requires_grad_(), q.clone().requires_grad_()
        z, _ = layer(QP(Qv, qv, G, h))
        grads.append(torch.autograd.grad((z * w).sum(), (Qv, qv)))
    for g_native, g_nls in zip(*grads):
        assert (g_native - g_nls).abs().max() < 1e-6


# ============================================================== (b) active constraints
@pytest.mark.parametrize("gradient", [
    "implicit", pytest.param("unrolled", marks=pytest.mark.slow)])  # a gradcheck each
def test_penalised_gradients_match_finite_differences(gradient):
    """With binding rows the layer's map is that of the penalised problem (one stage, no
    multipliers), which is smooth while the set of active hinges does not change."""
    Q, q, G, h = random_qp(4, n=3, m=6, seed=3, margin=None)
    layer = NLSLayer("gauss_newton", gradient, rho=1e2, max_iterations=50)
    z, info = layer(QP(Q, q, G, h))
    assert bool(info.active.any()) and bool((info.status != FAILED).all())

    def solve(q_, h_):
        return layer(QP(Q, q_, G, h_))[0]

    inputs = (q.clone().requires_grad_(), h.clone().requires_grad_())
    assert torch.autograd.gradcheck(solve, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_augmented_lagrangian_recovers_the_constrained_solution():
    qp = QP(*random_qp(64, seed=4, margin=None))
    z_ref, ref = QPLayer("native", "detached")(qp)
    assert bool(ref.active.any())
    plain, _ = NLSLayer("gauss_newton", "detached", rho=1e4)(qp)
    z, info = NLSLayer("gauss_newton", "detached", rho=1e4, rho_init=1.0,
                       multiplier_updates=3)(qp)
    assert (plain - z_ref).abs().max() > 1e-5  # the plain penalty is off by ~λ/ρ
    assert (z - z_ref).abs().max() < 1e-6
    assert bool((info.status == SOLVED).all()) and float(info.primal_residual.max()) < 1e-8
    assert torch.equal(info.active, ref.active)
    assert (info.duals - ref.duals).abs().max() < 1e-5


def test_infeasible_instances_are_flagged_not_raised():
    Q, q, G, h = random_qp(8, n=2, m=4, seed=5)
    eye = torch.eye(2, dtype=F64)
    G = torch.cat([eye, -eye]).expand(8, 4, 2).clone()
    h = torch.ones(8, 4, dtype=F64)
    h[0] = torch.tensor([-1.0, 5.0, -1.0, 5.0], dtype=F64)  # z ≤ −1 and z ≥ 1: empty
    z, info = NLSLayer("gauss_newton", "detached")(QP(Q, q, G, h))
    assert int(info.status[0]) == RELAXED and float(info.primal_residual[0]) > 0.5
    assert bool((info.status[1:] == SOLVED).all())
    assert bool(torch.isfinite(z).all())


def test_nonlinear_residual_and_constraint():
    """min ½‖z − y‖² on the unit disc, written with a nonlinear constraint ‖z‖² − 1 ≤ 0."""
    y = torch.tensor([[0.3, 0.2], [3.0, 4.0], [-2.0, 0.0]], dtype=F64)
    prob = NLSProblem(W=torch.eye(2, dtype=F64), r=y,
                      constraint=lambda z, p: (z * z).sum(-1, keepdim=True) - 1.0)
    # Gauss–Newton drops the constraint's curvature: linear convergence, a looser tol
    z, info = NLSLayer("gauss_newton", "detached", rho=1e2, rho_init=1.0,
                       multiplier_updates=4, tol=1e-5)(prob)
    expected = y / y.norm(dim=-1, keepdim=True).clamp_min(1.0)
    # to the tolerance asked for: the linear convergence stops 0.7–1.7e-6 from the
    # projection (measured with 4–6 multiplier updates), a wrong one is off by ≫ 1e-5
    assert (z - expected).abs().max() < 1e-5 and bool((info.status == SOLVED).all())
    # the same objective as a nonlinear residual
    z2, _ = NLSLayer("gauss_newton", "detached", rho=1e2, rho_init=1.0, multiplier_updates=4)(
        NLSProblem(residual=lambda z, p: z - p["y"], params={"y": y}, n=2,
                   constraint=prob.constraint))
    assert (z2 - expected).abs().max() < 1e-5  # the same point as above


# ============================================================== modes and errors
def test_gradient_modes_map_to_theseus_backward_modes():
    import theseus as th

    with torch.enable_grad():
        kinds = {g: NLSLayer(gradient=g, truncated_steps=2)._kwargs(last=True)
                 for g in ("implicit", "unrolled", "truncated")}
    assert kinds["implicit"]["backward_mode"] == th.BackwardMode.IMPLICIT
    assert kinds["unrolled"]["backward_mode"] == th.BackwardMode.UNROLL
    assert kinds["truncated"]["backward_mode"] == th.BackwardMode.TRUNCATED
    assert kinds["truncated"]["backward_num_iterations"] == 2
    Q, q, G, h = random_qp(4)
    qv = q.clone().requires_grad_()
    z, _ = NLSLayer(gradient="detached")(QP(Q, qv, G, h))
    assert not z.requires_grad  # detached: the solve is part of the environment
    z, _ = NLSLayer(gradient="implicit")(QP(Q, qv, G, h))
    assert z.requires_grad


@pytest.mark.parametrize("kwargs, match", [
    ({"optimizer": "newton"}, "unknown NLS optimizer"),
    ({"gradient": "exact"}, "unknown gradient mode"),
    ({"linear_solver": "cholmod"}, "unknown linear solver"),
    ({"rho": 0.0}, "rho must be a positive number"),
    ({"rho": 1e2, "rho_init": 1e3}, "rho_init"),
    ({"max_iterations": 0}, "max_iterations"),
    ({"truncated_steps": 30}, "truncated_steps"),
])
def test_bad_layer_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NLSLayer(**kwargs)


def test_bad_problems_raise_naming_the_field():
    eye = torch.eye(2, dtype=F64)
    r = torch.zeros(3, 2, dtype=F64)
    with pytest.raises(TypeError, match="NLSProblem or bilevel.QP"):
        NLSLayer()({"W": eye})
    with pytest.raises(ValueError, match="needs an objective"):
        NLSProblem(G=eye, h=torch.ones(2, dtype=F64))
    with pytest.raises(ValueError, match=r"NLSProblem\.r has shape"):
        NLSProblem(W=eye, r=torch.zeros(3, 4, dtype=F64))
    with pytest.raises(ValueError, match="W and NLSProblem.r must be given together"):
        NLSProblem(W=eye)
    with pytest.raises(ValueError, match=r"NLSProblem\.h contains NaN"):
        NLSProblem(W=eye, r=r, G=eye, h=torch.tensor([1.0, float("nan")], dtype=F64))
    with pytest.raises(ValueError, match="batch sizes do not broadcast"):
        NLSProblem(W=eye, r=r, G=eye, h=torch.ones(4, 2, dtype=F64))
    with pytest.raises(TypeError, match="share one dtype"):
        NLSProblem(W=eye.float(), r=r)
    with pytest.raises(ValueError, match="positive definite"):
        NLSProblem.from_qp(QP(-eye, torch.zeros(2, dtype=F64), eye, torch.ones(2, dtype=F64)))
    bad = NLSProblem(W=eye, r=r, constraint=lambda z, p: z.sum())  # not (B, k) rows
    with pytest.raises(ValueError, match=r"constraint\(z, params\) must return"):
        NLSLayer()(bad)


# ============================================================== BilevelPolicy
def test_bilevel_policy_runs_on_the_nls_layer():
    """The policy takes an NLSLayer as its lower-level solver (duck-typed layer)."""
    def lower(y, ctx):  # Euclidean projection onto a box, as a QP
        return QP.least_squares(torch.eye(3, dtype=y.dtype), y, ctx["G"], ctx["h"])

    eye = torch.eye(3, dtype=F64)
    ctx = {"G": torch.cat([eye, -eye]).expand(16, 6, 3), "h": torch.full((16, 6), 0.5, dtype=F64)}
    obs = torch.randn(16, 4, generator=torch.Generator().manual_seed(0), dtype=F64)
    with pytest.raises(ValueError, match="implicit"):
        BilevelPolicy(4, 3, lower, gradient="implicit", layer=NLSLayer(gradient="detached"))
    for mode, grad in (("detached", "detached"), ("implicit", "unrolled"),
                       ("implicit", "implicit")):
        torch.manual_seed(0)
        policy = BilevelPolicy(4, 3, lower, gradient=mode, hidden=(8,), action_scale=3.0,
                               layer=NLSLayer(gradient=grad, multiplier_updates=2)).double()
        torch.nn.init.normal_(policy.actor[-1].weight, std=1.0)
        step = policy.act(obs, ctx)
        assert float(step.action.abs().max()) <= 0.5 + 1e-5
        assert step.info.status.shape == (16,)
        if mode == "implicit":
            ev = policy.evaluate(obs, ctx, step.sample)
            ev.log_prob.sum().backward()
            assert float(policy.actor[0].weight.grad.abs().sum()) > 0


# ============================================================== (c) DQCT
def _dqct(n: int, scenario: str = "left", steps: int = 0, seed: int = 0):
    """States of a rolled-out sim (NLS context) and the QP context of the same states."""
    params = SimParams()
    sim = DQCTSim(make_pool(scenario, "test"), n, params, seed=seed, context="nls",
                  fixed_assignment=True, dtype=F64)
    _, ctx = sim.reset(seed=seed)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        _, _, _, _, ctx, _ = sim.step(0.3 * torch.randn(n, 5, generator=g, dtype=F64)
                                      * sim.action_scale)
    walls, mask = sim.walls()
    return sim, ctx, constraint_rows(sim.state, walls, mask, params)


def _nls(gradient: str = "detached", params: SimParams | None = None):
    lower = {**NLS_CONFIG, "gradient": "implicit" if gradient != "detached" else "detached",
             "backward": gradient}
    return build_lower(lower, params or SimParams())


def test_dqct_nls_equals_the_qp_away_from_walls():
    sim, ctx, qp_ctx = _dqct(100, steps=5)
    far = ctx["d"].flatten(1).amin(1) > 0.3  # no collision row acts in either (checked)
    assert int(far.sum()) >= 15
    ctx = {k: v[far] for k, v in ctx.items()}
    qp_ctx = {k: v[far] for k, v in qp_ctx.items()}
    y = 2.0 * torch.randn(int(far.sum()), 5, generator=torch.Generator().manual_seed(1),
                          dtype=F64) * sim.action_scale  # most leave the velocity box
    builder, layer = _nls()
    z, info = layer(builder(y, ctx))
    z_qp, info_qp = QPLayer("native", "detached")(DQCTLowerLevel(sim.params)(y, qp_ctx))
    assert bool(info.active[:, :14].any())  # velocity rows bind
    assert not bool(info.active[:, 14:].any()) and not bool(info_qp.active[:, 14:].any())
    assert (z - z_qp).abs().max() < 1e-6
    assert bool((info.status == SOLVED).all()), info.counts()


def test_dqct_nls_keeps_the_next_pose_clear_near_walls():
    """Commands driving the closest body straight into its wall at 10× the speed limit:
    the exact signed distance of the next pose stays ≥ d_safe (up to the penalty's λ/ρ),
    where the linearised QP is more conservative (α < 1) or less exact."""
    sim, ctx, qp_ctx = _dqct(64, steps=0)
    walls, mask = sim.walls()
    d, _, _, normal = box_box_distance(sim.bodies()[:, :, None], walls[:, None])
    d = torch.where(mask[:, None], d, torch.full_like(d, float("inf")))
    k = d.flatten(1).argmin(1)
    towards = -normal.flatten(1, 2)[torch.arange(64), k]
    th = sim.state[:, 2]
    c, s = torch.cos(th), torch.sin(th)
    v = 8.0 * torch.stack([c * towards[:, 0] + s * towards[:, 1],
                           -s * towards[:, 0] + c * towards[:, 1]], -1)
    y = torch.cat([v, torch.full((64, 1), 3.0, dtype=F64), torch.zeros(64, 2, dtype=F64)], -1)
    builder, layer = _nls()
    z, info = layer(builder(y, ctx))
    d_safe = sim.params.lower.d_safe
    d_next = next_pose_distances(ctx["state"], z, ctx["walls"], sim.params)
    d_next = torch.where(ctx["wall_valid"], d_next, torch.full_like(d_next, 1e9))
    assert float(d_next.min()) >= d_safe - 1e-4
    assert bool((info.status != FAILED).all()), info.counts()
    assert bool(info.active[:, 14:].any())  # collision rows were needed
    # the exact distance over *all* walls (not only the nearest few the rows use)
    nxt = sim.state.clone()
    sim.state = next_pose_state(sim, z)
    assert float(sim.clearance().min()) >= d_safe - 1e-4
    sim.state = nxt
    # the QP lower level's next pose keeps a margin too (its rows are linearised)
    z_qp, _ = QPLayer("native", "detached")(DQCTLowerLevel(sim.params)(y, qp_ctx))
    d_qp = next_pose_distances(ctx["state"], z_qp, ctx["walls"], sim.params)
    assert float(torch.where(ctx["wall_valid"], d_qp, torch.full_like(d_qp, 1e9)).min()) > 0


def next_pose_state(sim: DQCTSim, z: torch.Tensor) -> torch.Tensor:
    from blct.model.kinematics import integrate

    return integrate(sim.state, z, sim.params.dt)


@pytest.mark.parametrize("yaw_weight, tol_unrolled", [
    (0.05, 1e-3), pytest.param(None, 3e-2, marks=pytest.mark.slow)])  # central differences
def test_dqct_nls_gradients_match_finite_differences(yaw_weight, tol_unrolled):
    """Unrolled gradients of the DQCT NLS lower level (exact signed distances, active
    collision rows) against central differences; implicit ones are exact where only
    linear rows are active (its Gauss–Newton Hessian drops the rows' curvature).

    Unrolled through Gauss–Newton, the derivative on curved rows is as good as the
    derivative iteration has converged when the primal one stops: 2.7e-4 with DESIGN's
    yaw weight ε = 0.05, 2.2e-2 with the default ε = 10 (measured; more iterations do not
    change it, the solve has converged). Linear-row instances stay exact with both."""
    params = SimParams() if yaw_weight is None else SimParams(
        lower=LowerParams(yaw_weight=yaw_weight))
    sim, ctx, _ = _dqct(64, steps=0)
    g = torch.Generator().manual_seed(3)
    y0 = 1.5 * torch.randn(64, 5, generator=g, dtype=F64) * sim.action_scale
    w = torch.randn(64, 5, generator=g, dtype=F64)
    u = torch.randn(64, 5, generator=g, dtype=F64)
    builder, detached = _nls("detached", params)
    eps = 1e-6
    fd = ((detached(builder(y0 + eps * u, ctx))[0] - detached(builder(y0 - eps * u, ctx))[0])
          * w).sum(-1) / (2 * eps)
    for gradient, tol_nonlinear in (("unrolled", tol_unrolled), ("implicit", None)):
        _, layer = _nls(gradient, params)
        y = y0.clone().requires_grad_()
        z, info = layer(builder(y, ctx))
        (grad,) = torch.autograd.grad((z * w).sum(), y)
        err = ((grad * u).sum(-1) - fd).abs() / (1 + fd.abs())
        curved = info.active[:, 14:].any(1)
        assert bool(curved.any()) and bool((~curved).any())
        assert float(err[~curved].max()) < 1e-4, gradient
        if tol_nonlinear is not None:
            assert float(err[curved].max()) < tol_nonlinear, gradient


@pytest.mark.slow  # the one-step safety near walls is test_dqct_nls_keeps_the_next_pose_clear
def test_dqct_nls_rollout_is_collision_free():
    """N(0, 3·scale) commands for 10 steps: no collision, and ≤ 1 % of the solves not
    certified (Gauss–Newton stalls on curved active rows at a stiff ρ: it leaves the
    iterate near-feasible, but not stationary to tolerance)."""
    sim, ctx, _ = _dqct(24, steps=0, seed=1)
    builder, layer = _nls()
    g = torch.Generator().manual_seed(4)
    failed = 0
    for _ in range(10):
        y = 3.0 * torch.randn(24, 5, generator=g, dtype=F64) * sim.action_scale
        z, info = layer(builder(y, ctx))
        failed += int((info.status == FAILED).sum())
        d_next = next_pose_distances(ctx["state"], z, ctx["walls"], sim.params)
        assert float(torch.where(ctx["wall_valid"], d_next, 1.0).min()) \
            >= sim.params.lower.d_safe - 1e-4
        _, _, term, _, ctx, sim_info = sim.step(z)
        if "episode_metrics" in sim_info:
            assert float(sim_info["episode_metrics"]["collision"][term].sum()) == 0
        assert float(sim.clearance().min()) > 0
    assert failed <= 0.01 * 10 * 24, failed


def test_nls_config_builds_the_requested_modes():
    builder, layer = _nls("truncated")
    assert isinstance(builder, DQCTNLSLowerLevel) and layer.gradient == "truncated"
    assert layer.rho == NLS_CONFIG["solver"]["rho"]
    _, layer = build_lower({**NLS_CONFIG, "gradient": "detached"}, SimParams())
    assert layer.gradient == "detached"
    with pytest.raises(KeyError, match="context='nls'"):
        builder(torch.zeros(2, 5, dtype=F64), {"G": torch.zeros(2, 14, 5), "h": torch.zeros(2, 14)})
