"""Batched dense quadratic programs: the data a lower level hands to a :class:`QPLayer`.

``min_z ½ zᵀQz + qᵀz  s.t.  Gz ≤ h,  Az = b`` with Q positive definite, for a batch of
B instances (B may be 0). Unbatched pieces broadcast over the batch, so a problem with
fixed Q and state-dependent constraints stores Q once.

Validation (every error names the field): tensors of a floating dtype with the right
dims and shapes (float64, float32, float16 or bfloat16: the native backend solves all of
them in float64 and returns z and the report in the problem's dtype, a z beyond that
dtype's range as FAILED with z = 0); one dtype and one device for all fields — mixing
them is rejected (:class:`DTypeMismatchError`, a ValueError and a TypeError), not
promoted, because promotion would silently change the output's and the gradients'
dtype; finite values
(an inf in float32 is reported as an overflow); a symmetric Q, to 1e-8 of each
instance's max |Q| in float64 (100 ulps otherwise) — the solvers read one triangle, so a
non-symmetric Q would be solved as a different problem and reported solved. Each check is
one pass over its field.

``QP(..., check_values=False)`` is the documented opt-in for builders whose values are
finite and whose Q is symmetric *by construction* (constants validated once, inputs
checked by the builder itself, e.g. :mod:`acrl.tasks`' facet builder): it keeps every
structural check above (dims, shapes, dtypes, devices, batch sizes; no pass over the data)
and skips the passes over the values (finiteness of each field, symmetry of Q), which are
most of a small batch's construction cost. A NaN or inf then reaches the solver unnamed:
the native backend reports every instance whose data hold a non-finite value (h_j = +inf
included) FAILED, with z = 0, zero gradients and its residuals computed on the data as
they are (NaN or inf where the data make them so), instead of an error naming the field;
the other instances of the batch are solved as usual. So the default stays ``True``.
"""

from __future__ import annotations

from dataclasses import KW_ONLY, InitVar, dataclass

import numpy as np
import torch
from torch import Tensor

from bilevel._numba import AVAILABLE, njit


class DTypeMismatchError(TypeError, ValueError):
    """Fields of one problem in different dtypes.

    Both a ``ValueError`` (bad data, like every other validation error) and, as it always
    was, a ``TypeError``, so callers catching either keep working.
    """


def _symmetry_tol(dtype: torch.dtype) -> float:
    """Largest |Q − Qᵀ| accepted, relative to the instance's max |Q|: 1e-8 in float64,
    100 ulps otherwise (1.2e-5 in float32). Rounding of a product such as MMᵀ or WᵀW
    stays far below it; a genuinely non-symmetric Q does not."""
    return 1e-8 if dtype == torch.float64 else 100 * torch.finfo(dtype).eps


def _check_structure(name: str, x: Tensor, ndim: int, owner: str) -> Tensor:
    """Type, dims and dtype of one field (no pass over the data)."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{owner}.{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim not in (ndim, ndim + 1):
        raise ValueError(
            f"{owner}.{name} must have {ndim} dims (unbatched) or {ndim + 1} (batched), "
            f"got shape {tuple(x.shape)}"
        )
    if not x.dtype.is_floating_point:
        raise TypeError(f"{owner}.{name} must be a floating-point tensor (float64, float32, "
                        f"float16 or bfloat16), got {x.dtype}")
    return x if x.ndim == ndim + 1 else x.unsqueeze(0)


def _not_finite_message(label: str, x: Tensor) -> str:
    """What is wrong with a non-finite tensor: counts, first index, overflow hint."""
    bad = ~torch.isfinite(x)
    nan = int(torch.isnan(x).sum())
    inf = int(bad.sum()) - nan
    first = tuple(int(i) for i in bad.nonzero()[0])
    msg = (f"{label} contains NaN or inf (not finite): {nan} NaN and {inf} inf of "
           f"{x.numel()} entries, the first at index {first} (shape {tuple(x.shape)})")
    if inf:
        big = torch.finfo(x.dtype).max
        msg += (f"; {x.dtype} overflows to inf beyond ±{big:.3g} (a larger value cast to "
                f"{x.dtype}, or an overflowing product): rescale the data")
        if x.dtype == torch.float32:
            msg += " or use float64"
    return msg


def _all_finite(x: Tensor) -> bool:
    """One reduction (a NaN/inf anywhere makes the sum non-finite); the elementwise test
    only runs when the sum overflowed or something is wrong. On CPU through numpy: the
    same pass, without torch's per-op overhead (≈ 2 µs instead of ≈ 6 µs a field, and QP
    construction is on the hot path)."""
    if x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64):
        a = x.detach().numpy()
        return bool(np.isfinite(a.sum())) or bool(np.isfinite(a).all())
    return bool(torch.isfinite(x.sum())) or bool(torch.isfinite(x).all())


def _check_finite(name: str, x: Tensor, owner: str) -> None:
    if not _all_finite(x):
        raise ValueError(_not_finite_message(f"{owner}.{name}", x))


def check_field(name: str, x: Tensor, ndim: int, owner: str = "QP") -> Tensor:
    """Validate one (optionally batched) problem field; errors read ``owner.name``.

    Returns the field with a leading batch dimension. Shared by :class:`QP` and
    :class:`bilevel.nls.problem.NLSProblem`.
    """
    x = _check_structure(name, x, ndim, owner)
    _check_finite(name, x, owner)
    return x


if AVAILABLE:
    @njit(cache=True)
    def _first_asymmetric(Q, tol):
        """Index of the first instance with max |Q − Qᵀ| > tol · max |Q|, or −1.

        One pass over the lower triangle: the torch equivalent (Q − Qᵀ on a transposed
        view, two reductions) costs ≈ 4× as much on the (4096, 5, 5) batches of DQCT.
        """
        n = Q.shape[1]
        for b in range(Q.shape[0]):
            asym = 0.0
            scale = 0.0
            for i in range(n):
                scale = max(scale, abs(Q[b, i, i]))
                for j in range(i):
                    lo, up = Q[b, i, j], Q[b, j, i]
                    asym = max(asym, abs(lo - up))
                    scale = max(scale, abs(lo), abs(up))
            if asym > tol * scale:
                return b
        return -1


def _check_symmetric(Q: Tensor) -> None:
    """Reject a non-symmetric Q: the solvers read one triangle (Cholesky), so they would
    silently solve a different problem and report it solved."""
    tol = _symmetry_tol(Q.dtype)
    if AVAILABLE and Q.device.type == "cpu" and Q.dtype in (torch.float32, torch.float64):
        bad = int(_first_asymmetric(Q.detach().numpy(), tol))
        if bad < 0:
            return
    else:
        asym = (Q - Q.mT).abs().amax((-2, -1))
        over = asym > tol * Q.abs().amax((-2, -1))
        if not bool(over.any()):
            return
        bad = int(over.nonzero()[0, 0])
    Qb = Q[bad].detach()
    worst, scale = float((Qb - Qb.mT).abs().max()), float(Qb.abs().max())
    raise ValueError(
        f"QP.Q must be symmetric: instance {bad} has max |Q − Qᵀ| = {worst:.3g} > "
        f"{tol:g} · max |Q| = {tol * scale:.3g} ({Q.dtype}); the solvers read one "
        "triangle of Q, so pass the symmetric part ½(Q + Qᵀ) (same objective)"
    )


def _validate(Q, q, G, h, A, b, values: bool = True):
    """Shapes, dtypes, devices, finiteness and symmetry; every error names the field.

    The cheap structural checks run first, so a dtype or device mix is reported as such
    (and before any pass over the data). ``values=False``: the structural checks only
    (``QP(..., check_values=False)``).
    """
    Q_in, q_in, G_in, h_in, A_in, b_in = Q, q, G, h, A, b
    Q = _check_structure("Q", Q, 2, "QP")
    q = _check_structure("q", q, 1, "QP")
    G = _check_structure("G", G, 2, "QP")
    h = _check_structure("h", h, 1, "QP")
    Qs, qs, Gs, hs = Q.shape, q.shape, G.shape, h.shape  # each read builds a Size: once
    n = Qs[-1]
    if Qs[-2] != n:
        raise ValueError(f"QP.Q must be square (..., n, n), got shape {tuple(Qs)}")
    if n == 0:
        raise ValueError(f"QP.Q has shape {tuple(Qs)}: a QP needs at least one variable")
    if qs[-1] != n:
        raise ValueError(f"QP.q has shape {tuple(qs)}, expected (..., {n}) to match Q")
    if Gs[-1] != n:
        raise ValueError(f"QP.G has shape {tuple(Gs)}, expected (..., m, {n})")
    if hs[-1] != Gs[-2]:
        raise ValueError(
            f"QP.h has shape {tuple(hs)}, expected (..., {Gs[-2]}) to match G"
        )
    if (A is None) != (b is None):
        raise ValueError("QP.A and QP.b must be given together")
    fields = {"Q": Q, "q": q, "G": G, "h": h}
    if A is not None:
        A = _check_structure("A", A, 2, "QP")
        b = _check_structure("b", b, 1, "QP")
        if A.shape[-1] != n:
            raise ValueError(f"QP.A has shape {tuple(A.shape)}, expected (..., p, {n})")
        if b.shape[-1] != A.shape[-2]:
            raise ValueError(
                f"QP.b has shape {tuple(b.shape)}, expected (..., {A.shape[-2]}) to match A"
            )
        if A.shape[-2] == 0:
            A = b = None
        else:
            fields.update(A=A, b=b)
    dtype = Q.dtype  # dtypes are singletons: identity is the cheap common case
    if not all(v.dtype is dtype for v in fields.values()):
        _check_same("dtype", {k: v.dtype for k, v in fields.items()})
    _check_same_device(fields)
    batch = {v.shape[0] for v in fields.values()}
    batch.discard(1)
    if len(batch) > 1:
        sizes = {k: v.shape[0] for k, v in fields.items()}
        raise ValueError(f"QP batch sizes do not broadcast: {sizes}")
    if not values:
        return Q, q, G, h, A, b
    raw = {"Q": Q_in, "q": q_in, "G": G_in, "h": h_in, "A": A_in, "b": b_in}
    for name in fields:  # on the tensors as passed, so indices in errors are the user's
        _check_finite(name, raw[name], "QP")
    _check_symmetric(Q)
    return Q, q, G, h, A, b


def _check_same_device(fields: dict[str, Tensor], owner: str = "QP") -> None:
    """:func:`_check_same` on the devices, without building a device object per field
    when all are on the CPU (the common case, and QP construction is on the hot path)."""
    if all(v.is_cpu for v in fields.values()):
        return
    _check_same("device", {k: v.device for k, v in fields.items()}, owner)


def _check_same(what: str, values: dict, owner: str = "QP") -> None:
    """All fields in one dtype / on one device: mixing them is a builder bug, so it is
    rejected rather than promoted (promotion would silently change the output dtype and
    the gradients' dtype, or move data between devices)."""
    if len(set(values.values())) <= 1:
        return
    groups: dict = {}
    for name, v in values.items():
        groups.setdefault(v, []).append(name)
    parts = "; ".join(f"{', '.join(names)}: {v}" for v, names in groups.items())
    if what == "dtype":
        raise DTypeMismatchError(
            f"{owner} fields must share one dtype, got {parts}; cast them to one dtype "
            "(e.g. all .double()) before building the QP")
    raise ValueError(f"{owner} fields must share one device, got {parts}; move them to "
                     "one device before building the QP")


@dataclass(frozen=True)
class QP:
    """A batch of QPs. Validated on construction (``check_values=False``, keyword only:
    the structural checks alone, for builders whose values are finite and Q symmetric by
    construction; see the module docstring).

    After validation every field has a leading batch dimension (possibly 1, meaning
    shared by the whole batch); :attr:`batch_size` is the broadcast size.
    """

    Q: Tensor  # (B|1, n, n)
    q: Tensor  # (B|1, n)
    G: Tensor  # (B|1, m, n)
    h: Tensor  # (B|1, m)
    A: Tensor | None = None  # (B|1, p, n)
    b: Tensor | None = None  # (B|1, p)
    _: KW_ONLY
    # False: structural checks only, no pass over the values (see the module docstring).
    check_values: InitVar[bool] = True

    def __post_init__(self, check_values: bool) -> None:
        fields = _validate(self.Q, self.q, self.G, self.h, self.A, self.b, check_values)
        for name, value in zip("QqGhAb", fields):
            object.__setattr__(self, name, value)

    @classmethod
    def least_squares(
        cls,
        W: Tensor,
        r: Tensor,
        G: Tensor,
        h: Tensor,
        A: Tensor | None = None,
        b: Tensor | None = None,
    ) -> QP:
        """``min ½‖Wz − r‖²``: Q = WᵀW, q = −Wᵀr. W must have full column rank.

        Errors are about what was passed (``QP.least_squares.W`` / ``.r``), including a
        product WᵀW or Wᵀr that overflows although W and r are finite.
        """
        owner = "QP.least_squares"
        fields = {"W": W, "r": r, "G": G, "h": h, "A": A, "b": b}
        given: dict[str, Tensor] = {k: v for k, v in fields.items()
                                    if isinstance(v, Tensor) and v.dtype.is_floating_point}
        W = _check_structure("W", W, 2, owner)
        r = _check_structure("r", r, 1, owner)
        if r.shape[-1] != W.shape[-2]:
            raise ValueError(
                f"{owner}.r has shape {tuple(r.shape)}, expected (..., {W.shape[-2]}) to "
                "match W"
            )
        _check_same("dtype", {k: v.dtype for k, v in given.items()}, owner)
        _check_same("device", {k: v.device for k, v in given.items()}, owner)
        _check_finite("W", given["W"], owner)
        _check_finite("r", given["r"], owner)
        Q = W.transpose(-1, -2) @ W
        q = -(W.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)
        for name, x, formula in (("Q", Q, "WᵀW"), ("q", q, "−Wᵀr")):
            if not _all_finite(x):
                raise ValueError(
                    f"{owner}: {name} = {formula} overflows {x.dtype} (not finite) although "
                    f"W and r are finite: max |W| = {float(W.abs().max()):.3g}, max |r| = "
                    f"{float(r.abs().max()):.3g}, {x.dtype} ends at ±"
                    f"{torch.finfo(x.dtype).max:.3g}; rescale W or r"
                    + (" or use float64" if x.dtype == torch.float32 else ""))
        return cls(Q, q, G, h, A, b)

    # ------------------------------------------------------------------ properties
    @property
    def n(self) -> int:
        return self.Q.shape[-1]

    @property
    def m(self) -> int:
        return self.G.shape[-2]

    @property
    def p(self) -> int:
        return 0 if self.A is None else self.A.shape[-2]

    @property
    def batch_size(self) -> int:
        # The size that is not 1 (not the largest: a batch of 0 broadcasts with 1 too).
        for x in (self.Q, self.q, self.G, self.h, self.A, self.b):
            if x is not None and (s := x.shape[0]) != 1:
                return s
        return 1

    @property
    def dtype(self) -> torch.dtype:
        return self.Q.dtype

    @property
    def device(self) -> torch.device:
        return self.Q.device

    def expanded(self) -> QP:
        """All fields expanded (as views) to the full batch size."""
        B = self.batch_size
        Q, q, G, h, A, b = self.Q, self.q, self.G, self.h, self.A, self.b
        # A field already of the batch size is its own view (one torch call fewer each).
        if Q.shape[0] != B:
            Q = Q.expand(B, -1, -1)
        if q.shape[0] != B:
            q = q.expand(B, -1)
        if G.shape[0] != B:
            G = G.expand(B, -1, -1)
        if h.shape[0] != B:
            h = h.expand(B, -1)
        if A is not None and A.shape[0] != B:
            A = A.expand(B, -1, -1)
        if b is not None and b.shape[0] != B:
            b = b.expand(B, -1)
        return QP.trusted(Q, q, G, h, A, b)

    @classmethod
    def trusted(cls, Q: Tensor, q: Tensor, G: Tensor, h: Tensor, A: Tensor | None = None,
                b: Tensor | None = None) -> QP:
        """A QP from fields that already passed validation (batched, same dtype/device).

        For library internals that re-wrap validated data (views, casts, subsets): skips
        the checks, which cost a pass over the data each.
        """
        qp = object.__new__(cls)
        put = object.__setattr__
        put(qp, "Q", Q)
        put(qp, "q", q)
        put(qp, "G", G)
        put(qp, "h", h)
        put(qp, "A", A)
        put(qp, "b", b)
        return qp

    def objective(self, z: Tensor) -> Tensor:
        """½zᵀQz + qᵀz per instance, (B,)."""
        Qz = (self.Q @ z.unsqueeze(-1)).squeeze(-1)
        return 0.5 * (z * Qz).sum(-1) + (self.q * z).sum(-1)

    def violation(self, z: Tensor) -> Tensor:
        """Largest constraint violation per instance, (B,): max(Gz − h, |Az − b|, 0)."""
        viol = ((self.G @ z.unsqueeze(-1)).squeeze(-1) - self.h).clamp_min(0).amax(-1)
        if self.A is not None:
            assert self.b is not None
            eq = ((self.A @ z.unsqueeze(-1)).squeeze(-1) - self.b).abs().amax(-1)
            viol = torch.maximum(viol, eq)
        return viol
