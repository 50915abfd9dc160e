"""When the model's torch functions hand over to their compiled kernels, and the arrays
the kernels read."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from bilevel._numba import AVAILABLE, Kernel, check_kernel


def kernel_applies(kernel: Kernel, *tensors: Tensor) -> bool:
    """Whether to run a compiled CPU kernel (:mod:`blct.model.kernels`) instead of torch.

    ``kernel="auto"``: when numba is available, every tensor is on the CPU and none needs a
    gradient; ``"torch"`` forces torch; ``"numba"`` requires the kernel (the same switch as
    :attr:`bilevel.NativeOptions.kernel`).
    """
    check_kernel(kernel)
    usable = AVAILABLE and all(
        t.device.type == "cpu" and not t.requires_grad for t in tensors)
    if kernel == "numba" and not usable:
        raise ValueError('kernel="numba" needs numba and CPU tensors without gradients')
    return usable if kernel == "auto" else kernel == "numba"


def float64_numpy(x: Tensor) -> np.ndarray:
    """A detached, contiguous float64 numpy copy (or view) of ``x``, for the kernels."""
    return x.detach().to(torch.float64).contiguous().numpy()
