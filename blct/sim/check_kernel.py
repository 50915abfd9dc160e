"""The compiled validity check of a simulator state (numba): run before every step, since the
kernels index the pool without bounds checks (see :mod:`blct.sim.validation`)."""

from __future__ import annotations

from bilevel._numba import njit
from blct.model.kernel_cache import drop_stale_cache

__all__ = ["first_invalid"]


@njit(cache=True)
def _first_bad_row(a, lo, hi):
    """The first row of the 2-D ``a`` with an entry outside ``[lo, hi]`` (NaN included),
    or −1: one pass, branch-predictable in the common all-valid case."""
    for b in range(a.shape[0]):
        ok = True
        for i in range(a.shape[1]):
            x = a[b, i]
            ok &= (x >= lo) & (x <= hi)
        if not ok:
            return b
    return -1


@njit(cache=True)
def first_invalid(index, n_instances, steps, max_steps, state, last_cmd, robot_vel,
                  loco_vel, loco_drift, loco_bias, loco_yaw_error, loco_phase, loco_params,
                  prev_dist, ep_return, path_length, action, limit, param_limit):
    """``(field, environment)`` of the first invalid entry of a simulator state and action,
    or ``(-1, -1)``. Field codes in the order of ``blct.sim.base._CHECKED``: 0 ``index``
    outside
    ``0..n_instances−1``; 1 ``steps`` outside ``0..max_steps−1``; 2–10 ``state``,
    ``last_cmd``, ``robot_vel``, the locomotion fields (``loco_params`` within ``[0, param_limit]``)
    and 11 ``prev_dist`` NaN or beyond ``±limit``; 12–14 ``ep_return``, ``path_length``,
    ``action`` (``(N, 5)`` or no rows) not finite. Every floating field comes as a 2-D
    array ``(N, k)``.

    Run before every step (the kernels index the pool without bounds checks): one pass
    per field in the common case.
    """
    for b in range(index.shape[0]):
        if not (index[b] >= 0 and index[b] < n_instances):
            return 0, b
    for b in range(index.shape[0]):
        if not (steps[b] >= 0 and steps[b] < max_steps):
            return 1, b
    big = 1.7976931348623157e308  # the largest float64: within ±big is finite
    r = _first_bad_row(state, -limit, limit)
    if r >= 0:
        return 2, r
    r = _first_bad_row(last_cmd, -limit, limit)
    if r >= 0:
        return 3, r
    r = _first_bad_row(robot_vel, -limit, limit)
    if r >= 0:
        return 4, r
    r = _first_bad_row(loco_vel, -limit, limit)
    if r >= 0:
        return 5, r
    r = _first_bad_row(loco_drift, -limit, limit)
    if r >= 0:
        return 6, r
    r = _first_bad_row(loco_bias, -limit, limit)
    if r >= 0:
        return 7, r
    r = _first_bad_row(loco_yaw_error, -limit, limit)
    if r >= 0:
        return 8, r
    r = _first_bad_row(loco_phase, -limit, limit)
    if r >= 0:
        return 9, r
    r = _first_bad_row(loco_params, 0.0, param_limit)
    if r >= 0:
        return 10, r
    r = _first_bad_row(prev_dist, -limit, limit)
    if r >= 0:
        return 11, r
    r = _first_bad_row(ep_return, -big, big)
    if r >= 0:
        return 12, r
    r = _first_bad_row(path_length, -big, big)
    if r >= 0:
        return 13, r
    r = _first_bad_row(action, -big, big)
    if r >= 0:
        return 14, r
    return -1, -1


# numba keys a cached kernel on its own file only, and these kernels inline code and frozen
# constants of other files: drop this module's cache when one of them changed (found, not
# listed: blct.model.kernel_cache), before any kernel's first call reads it
drop_stale_cache(__file__, globals())
