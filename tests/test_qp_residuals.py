"""Property: every status comes with the true residuals of what is returned (issue 28).

Hypothesis draws small batches of QPs — feasible, infeasible (two contradictory rows),
with a singular or non-convex Q, with one row scaled by up to 1e100, with equality rows,
and with a NaN or ±inf in one instance's data behind ``QP(..., check_values=False)`` — and
solves them with every native configuration. For every instance, whatever its status:

- z is finite; an instance whose data hold a NaN or inf is FAILED with z = 0;
- ``primal_residual`` is the largest distance of the returned z from a constraint,
  ``max_j (g_j·z − h_j)₊ / ‖g_j‖₂`` over every inequality row (the rows a RELAXED point
  violates included: they were left out, so an infeasible QP reported 0.0) and
  ``|a_k·z − b_k| / ‖a_k‖₂`` over the equality rows, recomputed here in numpy from the
  returned z and the data;
- ``dual_residual`` is ``‖Qz + q + Gᵀλ + Aᵀν‖∞`` of the returned z and multipliers;

both to rounding (relative to the magnitudes of the terms they sum), and non-finite
exactly where the data make the recomputed value so. Profiles: tests/conftest.py (``ci``
by default; ``HYPOTHESIS_PROFILE=long`` for the deep run recorded in docs/performance.md).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import event, example, given, note  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from bilevel import FAILED, QP, RELAXED, SOLVED, QPLayer  # noqa: E402

torch.set_num_threads(1)

CONFIGS = [dict(), dict(method="interior_point"), dict(kernel="torch")]
# Rounding allowance of a recomputed residual, relative to the magnitudes of its terms:
# float64 outputs are the solver's own numbers; float32 ones are rounded after the
# residuals were taken (in float64), so the recomputation differs by float32's rounding.
REL = {torch.float64: 1e-11, torch.float32: 1e-5}


@st.composite
def cases(draw):
    n = draw(st.integers(1, 5))
    return dict(
        n=n,
        m=draw(st.integers(0, 10)),
        p=draw(st.integers(0, min(n, 2))),
        batch=draw(st.sampled_from([1, 2, 7, 40])),
        q_kind=draw(st.sampled_from(["pd", "pd", "singular", "indefinite"])),
        infeasible=draw(st.sampled_from([0.0, 0.0, 0.5, 1.0])),
        log_row=draw(st.sampled_from([0, 0, 0, 8, 20, 100])),  # one row's scale, log10
        corrupt=draw(st.sampled_from([None, None, "Q", "q", "G", "h", "A", "b"])),
        value=draw(st.sampled_from([float("nan"), float("inf"), float("-inf")])),
        dtype=draw(st.sampled_from(["float64", "float64", "float32"])),
        config=draw(st.integers(0, len(CONFIGS) - 1)),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


def build(c: dict) -> tuple[dict, np.ndarray]:
    """The data (numpy float64) and which instances hold a non-finite value."""
    rng = np.random.default_rng(c["seed"])
    B, n, m, p = c["batch"], c["n"], c["m"], c["p"]
    U = np.linalg.qr(rng.standard_normal((B, n, n)))[0]
    eig = rng.uniform(0.1, 1.0, (B, n))
    if c["q_kind"] != "pd":
        eig[:, 0] = 0.0 if c["q_kind"] == "singular" else -0.5
    Q = (U * eig[:, None, :]) @ U.transpose(0, 2, 1)
    Q = 0.5 * (Q + Q.transpose(0, 2, 1))
    z0 = rng.standard_normal((B, n))
    q = 3.0 * rng.standard_normal((B, n))
    G = rng.standard_normal((B, m, n))
    h = np.einsum("bmn,bn->bm", G, z0) + rng.uniform(0.0, 1.0, (B, m))
    if m >= 2 and c["infeasible"] > 0:
        bad = rng.uniform(size=B) < c["infeasible"]
        G[bad, 1] = -G[bad, 0]
        h[bad, :2] = -1.0
    if m and c["log_row"]:
        G[:, 0] *= 10.0 ** c["log_row"]  # a narrow slab (h unchanged), as issue 28's row 6
    data = dict(Q=Q, q=q, G=G, h=h, A=None, b=None)
    if p:
        A = rng.standard_normal((B, p, n))
        data.update(A=A, b=np.einsum("bpn,bn->bp", A, z0))
    broken = np.zeros(B, dtype=bool)
    field = c["corrupt"]
    if field is not None and data[field] is not None and data[field].size:
        i = int(rng.integers(B))
        x = data[field][i].reshape(-1)
        x[int(rng.integers(x.size))] = c["value"]
        if field == "Q":  # keep it symmetric: the corrupted entry is on the diagonal
            k = int(rng.integers(n))
            data[field][i][k, k] = c["value"]
            data[field][i] = np.where(np.isfinite(data[field][i]), Q[i], data[field][i])
            data[field][i] = np.triu(data[field][i]) + np.triu(data[field][i], 1).T
        broken[i] = True
    return data, broken


def recomputed(data: dict, z: np.ndarray, lam: np.ndarray, nu: np.ndarray | None):
    """The documented residuals, independently (numpy, elementwise: no BLAS shortcut for
    0·inf), with the magnitudes that bound their rounding."""
    Q, q, G, h, A, b = (data[k] for k in ("Q", "q", "G", "h", "A", "b"))
    with np.errstate(all="ignore"):
        rows = [(np.einsum("bmn,bn->bm", G, z) - h, G,
                 np.einsum("bmn,bn->bm", np.abs(G), np.abs(z)) + np.abs(h))]
        if A is not None:
            rows.append((np.abs(np.einsum("bpn,bn->bp", A, z) - b), A,
                         np.einsum("bpn,bn->bp", np.abs(A), np.abs(z)) + np.abs(b)))
        primal = np.zeros(z.shape[0])
        p_scale = np.zeros(z.shape[0])
        for gap, M, own in rows:
            if gap.shape[1] == 0:
                continue
            norm = np.linalg.norm(M, axis=-1)
            dist = np.where(gap <= 0, 0.0, gap / norm)
            primal = np.maximum(primal, dist.max(-1))
            p_scale = np.maximum(p_scale, np.where(norm > 0, own / norm, 0.0).max(-1))
        r = (Q * z[:, None, :]).sum(-1) + q + (G * lam[:, :, None]).sum(1)
        terms = [np.abs(Q * z[:, None, :]).sum(-1), np.abs(q),
                 (np.abs(G) * np.abs(lam)[:, :, None]).sum(1)]
        if A is not None:
            r = r + (A * nu[:, :, None]).sum(1)
            terms.append((np.abs(A) * np.abs(nu)[:, :, None]).sum(1))
        dual = np.abs(r).max(-1)
        d_scale = np.max([t.max(-1) for t in terms], axis=0)
    return primal, p_scale, dual, d_scale


def agree(name: str, got: np.ndarray, want: np.ndarray, scale: np.ndarray, rel: float):
    fin = np.isfinite(want)
    assert (np.isfinite(got) == fin).all(), (name, got, want)
    assert (np.isnan(got) == np.isnan(want)).all(), (name, got, want)
    assert (got[~fin & ~np.isnan(want)] == want[~fin & ~np.isnan(want)]).all(), (name, got, want)
    err = np.abs(got[fin] - want[fin])
    bound = rel * (scale[fin] + np.abs(want[fin])) + 1e-300
    assert (err <= bound).all(), (name, got[fin][err > bound], want[fin][err > bound])


def check(c: dict) -> None:
    note(str(c))
    dtype = getattr(torch, c["dtype"])
    data, broken = build(c)
    fields = {k: None if v is None else torch.from_numpy(np.ascontiguousarray(v)).to(dtype)
              for k, v in data.items()}
    layer = QPLayer("native", "detached", **CONFIGS[c["config"]])
    z, info = layer(QP(**fields, check_values=False))
    status = info.status.numpy()
    for code, name in ((SOLVED, "SOLVED"), (RELAXED, "RELAXED"), (FAILED, "FAILED")):
        if (status == code).any():
            event(f"a {name} instance")  # (shown with --hypothesis-show-statistics)
    if broken.any():
        event("non-finite data")
    assert z.dtype == dtype and set(status.tolist()) <= {SOLVED, RELAXED, FAILED}
    assert bool(torch.isfinite(z).all()), "non-finite z"
    assert (status[broken] == FAILED).all() and float(z[broken].abs().sum()) == 0.0
    # The data as the solver saw them (cast to the dtype), z and multipliers as returned.
    seen = {k: None if v is None else v.double().numpy() for k, v in fields.items()}
    nu = None if info.eq_duals is None else info.eq_duals.double().numpy()
    primal, p_scale, dual, d_scale = recomputed(seen, z.double().numpy(),
                                                info.duals.double().numpy(), nu)
    rel = REL[dtype]
    agree("primal_residual", info.primal_residual.double().numpy(), primal, p_scale, rel)
    agree("dual_residual", info.dual_residual.double().numpy(), dual, d_scale, rel)


BASE = dict(n=2, m=4, p=0, batch=2, q_kind="pd", infeasible=0.0, log_row=0, corrupt=None,
            value=float("nan"), dtype="float64", config=0, seed=0)


@given(cases())
@example({**BASE, "infeasible": 1.0})  # RELAXED: reported 0.0 while z violated a row by 2
@example({**BASE, "log_row": 100})  # a row at 1e100: reported 1.8e78
@example({**BASE, "corrupt": "q"})  # a NaN in q: SOLVED with a NaN z
@example({**BASE, "corrupt": "h", "value": float("-inf")})  # h = −inf: the row ignored
@example({**BASE, "corrupt": "A", "p": 1, "config": 1, "value": float("inf")})
def test_every_status_comes_with_the_true_residuals(c):
    check(c)
