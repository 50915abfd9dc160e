"""Batched dense quadratic programs: the data a lower level hands to a :class:`QPLayer`.

``min_z ½ zᵀQz + qᵀz  s.t.  Gz ≤ h,  Az = b`` with Q positive definite, for a batch of
B instances. Unbatched pieces broadcast over the batch, so a problem with fixed Q and
state-dependent constraints stores Q once.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


def check_field(name: str, x: Tensor, ndim: int, owner: str = "QP") -> Tensor:
    """Validate one (optionally batched) problem field; errors read ``owner.name``.

    Returns the field with a leading batch dimension. Shared by :class:`QP` and
    :class:`bilevel.nls.NLSProblem`.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"{owner}.{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim not in (ndim, ndim + 1):
        raise ValueError(
            f"{owner}.{name} must have {ndim} dims (unbatched) or {ndim + 1} (batched), "
            f"got shape {tuple(x.shape)}"
        )
    if not x.dtype.is_floating_point:
        raise TypeError(f"{owner}.{name} must be float32 or float64, got {x.dtype}")
    # One reduction first (a NaN/inf anywhere makes the sum non-finite); the elementwise
    # test only runs when the sum overflowed or something is wrong.
    if not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{owner}.{name} contains NaN or inf (shape {tuple(x.shape)})")
    return x if x.ndim == ndim + 1 else x.unsqueeze(0)


def _validate(Q, q, G, h, A, b):
    """Shapes, dtypes, devices and finiteness; every error names the offending field."""
    Q = check_field("Q", Q, 2)
    q = check_field("q", q, 1)
    G = check_field("G", G, 2)
    h = check_field("h", h, 1)
    n = Q.shape[-1]
    if Q.shape[-2] != n:
        raise ValueError(f"QP.Q must be square (..., n, n), got shape {tuple(Q.shape)}")
    if q.shape[-1] != n:
        raise ValueError(f"QP.q has shape {tuple(q.shape)}, expected (..., {n}) to match Q")
    if G.shape[-1] != n:
        raise ValueError(f"QP.G has shape {tuple(G.shape)}, expected (..., m, {n})")
    if h.shape[-1] != G.shape[-2]:
        raise ValueError(
            f"QP.h has shape {tuple(h.shape)}, expected (..., {G.shape[-2]}) to match G"
        )
    if (A is None) != (b is None):
        raise ValueError("QP.A and QP.b must be given together")
    fields = {"Q": Q, "q": q, "G": G, "h": h}
    if A is not None:
        A = check_field("A", A, 2)
        b = check_field("b", b, 1)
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
    dtypes = {k: v.dtype for k, v in fields.items()}
    if len(set(dtypes.values())) > 1:
        raise TypeError(f"QP fields must share one dtype, got {dtypes}")
    devices = {k: v.device for k, v in fields.items()}
    if len(set(devices.values())) > 1:
        raise ValueError(f"QP fields must share one device, got {devices}")
    sizes = {k: v.shape[0] for k, v in fields.items()}
    batch = {s for s in sizes.values() if s != 1}
    if len(batch) > 1:
        raise ValueError(f"QP batch sizes do not broadcast: {sizes}")
    return Q, q, G, h, A, b


@dataclass(frozen=True)
class QP:
    """A batch of QPs. Validated on construction.

    After validation every field has a leading batch dimension (possibly 1, meaning
    shared by the whole batch); :attr:`batch_size` is the broadcast size.
    """

    Q: Tensor  # (B|1, n, n)
    q: Tensor  # (B|1, n)
    G: Tensor  # (B|1, m, n)
    h: Tensor  # (B|1, m)
    A: Tensor | None = None  # (B|1, p, n)
    b: Tensor | None = None  # (B|1, p)

    def __post_init__(self) -> None:
        fields = _validate(self.Q, self.q, self.G, self.h, self.A, self.b)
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
        """``min ½‖Wz − r‖²``: Q = WᵀW, q = −Wᵀr. W must have full column rank."""
        W = check_field("W", W, 2)
        r = check_field("r", r, 1)
        if r.shape[-1] != W.shape[-2]:
            raise ValueError(
                f"QP.r has shape {tuple(r.shape)}, expected (..., {W.shape[-2]}) to match W"
            )
        Q = W.transpose(-1, -2) @ W
        q = -(W.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)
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
        sizes = [self.Q.shape[0], self.q.shape[0], self.G.shape[0], self.h.shape[0]]
        if self.A is not None:
            sizes += [self.A.shape[0], self.b.shape[0]]
        return max(sizes)

    @property
    def dtype(self) -> torch.dtype:
        return self.Q.dtype

    @property
    def device(self) -> torch.device:
        return self.Q.device

    def expanded(self) -> QP:
        """All fields expanded (as views) to the full batch size."""
        B = self.batch_size

        def ex(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.expand(B, *x.shape[1:])

        return QP.trusted(ex(self.Q), ex(self.q), ex(self.G), ex(self.h), ex(self.A),
                          ex(self.b))

    @classmethod
    def trusted(cls, Q: Tensor, q: Tensor, G: Tensor, h: Tensor, A: Tensor | None = None,
                b: Tensor | None = None) -> QP:
        """A QP from fields that already passed validation (batched, same dtype/device).

        For library internals that re-wrap validated data (views, casts, subsets): skips
        the checks, which cost a pass over the data each.
        """
        qp = object.__new__(cls)
        for name, value in zip("QqGhAb", (Q, q, G, h, A, b)):
            object.__setattr__(qp, name, value)
        return qp

    def objective(self, z: Tensor) -> Tensor:
        """½zᵀQz + qᵀz per instance, (B,)."""
        Qz = (self.Q @ z.unsqueeze(-1)).squeeze(-1)
        return 0.5 * (z * Qz).sum(-1) + (self.q * z).sum(-1)

    def violation(self, z: Tensor) -> Tensor:
        """Largest constraint violation per instance, (B,): max(Gz − h, |Az − b|, 0)."""
        viol = ((self.G @ z.unsqueeze(-1)).squeeze(-1) - self.h).clamp_min(0).amax(-1)
        if self.A is not None:
            eq = ((self.A @ z.unsqueeze(-1)).squeeze(-1) - self.b).abs().amax(-1)
            viol = torch.maximum(viol, eq)
        return viol
