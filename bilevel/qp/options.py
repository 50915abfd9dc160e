"""The native backend's settings (:class:`NativeOptions`), apart from the solver so that every
stage of the interior-point path can take them without importing the dispatch."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bilevel._numba import Kernel, check_kernel


@dataclass(frozen=True)
class NativeOptions:
    """Solver settings. ``None`` tolerances pick a dtype-appropriate default."""

    max_iter: int = 40
    tol: float | None = None  # interior-point stopping tolerance (relative)
    elastic_penalty: float = 1e3  # ρ of the ℓ1 relaxation, scaled by (1 + ‖q‖∞)
    polish: bool = True
    regularization: float | None = None  # δ of the KKT regularisation (relative)
    refine_steps: int = 1
    kernel: Kernel = "auto"  # "auto" (compiled code on CPU when possible) | "torch" | "numba"
    # "auto": the compiled dual active-set method where it applies (CPU, no equality rows,
    # kernel != "torch"), with the interior point for what it cannot certify;
    # "interior_point": always the interior point (+ polish, elastic fallback).
    method: str = "auto"
    active_set_tol: float = 1e-10  # relative row violation the active-set method accepts

    def __post_init__(self) -> None:
        check_kernel(self.kernel, "NativeOptions.kernel")
        if self.method not in ("auto", "interior_point"):
            raise ValueError(
                f"NativeOptions.method must be auto|interior_point, not {self.method!r}")
        if self.max_iter < 1:
            raise ValueError(f"NativeOptions.max_iter must be ≥ 1, got {self.max_iter}")

    def resolved_tol(self, dtype: torch.dtype) -> float:
        if self.tol is not None:
            return self.tol
        return 1e-9 if dtype == torch.float64 else 1e-5

    def resolved_delta(self, dtype: torch.dtype) -> float:
        if self.regularization is not None:
            return self.regularization
        return 1e-11 if dtype == torch.float64 else 1e-6
