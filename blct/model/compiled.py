"""When the model's torch functions hand over to their compiled kernels, and the arrays
the kernels read."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def compiled_applies(compiled: bool | None, *tensors: Tensor) -> bool:
    """Whether to run a compiled CPU kernel (:mod:`blct.model.kernels`) instead of torch.

    ``compiled=None`` (auto): when numba is available, every tensor is on the CPU and none
    needs a gradient; ``False`` forces torch; ``True`` requires the kernel.
    """
    from bilevel._numba import AVAILABLE

    usable = AVAILABLE and all(
        t.device.type == "cpu" and not t.requires_grad for t in tensors)
    if compiled and not usable:
        raise ValueError("compiled=True needs numba and CPU tensors without gradients")
    return usable if compiled is None else bool(compiled)


def float64_numpy(x: Tensor) -> np.ndarray:
    """A detached, contiguous float64 numpy copy (or view) of ``x``, for the kernels."""
    return x.detach().to(torch.float64).contiguous().numpy()
