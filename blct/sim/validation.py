"""The simulator's input validation: every field, action and outside input checked before
anything reads it (see :mod:`blct.sim.simulator` for the contract)."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from blct.model.locomotion import PARAM_LIMIT
from blct.sim.base import _CHECKED, _FIELDS, STATE_LIMIT, STEPS_LIMIT, SimCore


class Validated(SimCore):
    """Structural and value checks of the state, actions, environment indices and the
    inputs of :meth:`~blct.sim.simulator.DQCTSim.observe_at`."""

    def _validate(self, action: Tensor | None = None, instances: bool = True) -> None:
        """Check the current state (and ``action``) before anything reads it, then bring
        the instance caches up to date (``instances``: the call reads them).

        Every field is checked structurally (a reassigned tensor of another shape, dtype
        or device would be read out of bounds by the kernels) and by value: instance
        indices within the pool, entries finite and within ±STATE_LIMIT. One compiled
        pass on the CPU path (a few µs at N = 1024), one device sync on the torch path.
        """
        d = self.__dict__
        for name, shape, dtype in self._specs:
            t = d[name]
            if (not isinstance(t, Tensor) or t.shape != shape or t.dtype != dtype
                    or t.device != self.device or t.requires_grad):
                got = (f"{tuple(t.shape)} {t.dtype} on {t.device}"
                       + (" requiring grad" if t.requires_grad else "")
                       if isinstance(t, Tensor) else type(t).__name__)
                raise ValueError(
                    f"sim.{name} must be a {dtype} tensor of shape {shape} on {self.device} "
                    f"(no grad), got {got} (reassigned? call reset() to start over)")
        self._check_values(d, len(self.pool), action, "call reset() to start over")
        if instances:
            self._refresh_instances()

    def _check_values(self, f: dict[str, Any], n_instances: int, action: Tensor | None,
                      hint: str) -> None:
        """Raise a ValueError naming the first invalid field of ``f`` (and ``action``)
        and its environments; see :meth:`_validate`."""
        if self._world is not None:
            from blct.sim.check_kernel import first_invalid

            N = self.num_envs
            check: Any = first_invalid  # (a numba dispatcher: its call is not typed)
            field, _ = check(
                f["index"].numpy(), n_instances, f["steps"].numpy(), STEPS_LIMIT,
                *(f[name].reshape(N, -1).numpy() for name in _CHECKED[2:-1]),
                self._no_action if action is None else action.numpy(), STATE_LIMIT,
                PARAM_LIMIT)
            if field < 0:
                return
        bad = self._bad_envs(f, n_instances, action)
        if not bool(bad.any()):
            return
        k = int(bad.any(1).nonzero()[0])  # the first invalid field (the order above)
        name = _CHECKED[k]
        envs = bad[k].nonzero().squeeze(-1).tolist()
        shown = f"environment(s) {envs[:10]}" + (" …" if len(envs) > 10 else "")
        if name == "action":
            raise ValueError(f"action contains NaN or inf for {shown}")
        if name == "index":
            values = f["index"][bad[k]][:10].tolist()
            raise ValueError(
                f"instance indices {values} of {shown} are out of range for this pool of "
                f"{n_instances} (a state from another pool? {hint})")
        value = f[name].reshape(self.num_envs, -1)[envs[0]].tolist()
        kind = _FIELDS[name][2]
        bound = f"{STATE_LIMIT:.0e}".replace("e+0", "e")
        limit = ("is negative or beyond 2^62" if name == "steps" else
                 f"is NaN, inf or beyond ±{bound}" if kind == "bounded" else
                 f"is negative, NaN, inf or beyond {PARAM_LIMIT:.0e}".replace("e+0", "e")
                 if kind == "nonneg" else
                 "is not finite")
        raise ValueError(f"{name} of {shown} {limit} (environment {envs[0]}: {value}); {hint}")

    def _bad_envs(self, f: dict[str, Any], n_instances: int, action: Tensor | None) -> Tensor:
        """``(fields, N)`` bool: which environments are invalid in each checked field."""
        N, lim = self.num_envs, STATE_LIMIT
        index = f["index"]
        steps = f["steps"]
        rows = [(index < 0) | (index >= n_instances), (steps < 0) | (steps >= STEPS_LIMIT)]
        for name in _CHECKED[2:-1]:
            t = f[name].reshape(N, -1)
            kind = _FIELDS[name][2]
            ok = ((t.abs() <= lim) if kind == "bounded" else ((t >= 0) & (t <= PARAM_LIMIT))
                  if kind == "nonneg" else torch.isfinite(t))
            rows.append(~ok.all(-1))
        rows.append(torch.zeros_like(rows[0]) if action is None
                    else ~torch.isfinite(action).all(-1))
        return torch.stack(rows)

    def _check_action(self, action: Tensor) -> Tensor:
        """Type, shape, dtype and device (the value check is in :meth:`_validate`)."""
        if not isinstance(action, Tensor):
            raise TypeError(f"action must be a torch.Tensor, got {type(action).__name__}")
        if action.shape != (self.num_envs, self.act_dim):
            raise ValueError(
                f"action must have shape ({self.num_envs}, {self.act_dim}), "
                f"got {tuple(action.shape)}"
            )
        if action.dtype != self.dtype:
            raise TypeError(f"action has dtype {action.dtype}, the simulator {self.dtype} "
                            "(cast it with .to(sim.dtype))")
        if action.device != self.device:
            raise ValueError(f"action is on {action.device}, the simulator on {self.device} "
                             "(move it with .to(sim.device))")
        return action.detach()  # commands are inputs: no autograd graph through the state

    def _check_envs(self, envs: Any) -> Tensor:
        """Environment indices ``0..N−1`` as a 1-D long tensor (the kernels read rows)."""
        envs = torch.as_tensor(envs, device=self.device)
        if envs.dtype == torch.bool or envs.is_floating_point() or envs.is_complex():
            raise TypeError(f"envs must hold integer environment indices, got {envs.dtype}")
        if envs.dim() != 1:
            raise ValueError(f"envs must be 1-D, got shape {tuple(envs.shape)}")
        if envs.numel() and not (0 <= int(envs.min()) and int(envs.max()) < self.num_envs):
            raise ValueError(f"envs must lie in 0..{self.num_envs - 1}, got "
                             f"{envs.min().item()}..{envs.max().item()}")
        return envs.long()

    def _check_input(self, name: str, t: Any, rows: int | None,
                     tail: tuple[int, ...] = (5,)) -> Tensor:
        """A ``(rows, *tail)`` pose, command or velocity of the simulator's dtype and
        device, finite and within ±STATE_LIMIT (``rows=None``: any positive number)."""
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != 1 + len(tail) or tuple(t.shape[1:]) != tail or t.shape[0] < 1 or (
                rows is not None and t.shape[0] != rows):
            dims = ", ".join(str(d) for d in tail)
            want = f"({rows}, {dims})" if rows is not None else f"(B, {dims}), B ≥ 1,"
            raise ValueError(f"{name} must have shape {want} got {tuple(t.shape)}")
        if t.dtype != self.dtype:
            raise TypeError(f"{name} has dtype {t.dtype}, the simulator {self.dtype}")
        if t.device != self.device:
            raise ValueError(f"{name} is on {t.device}, the simulator on {self.device}")
        t = t.detach()
        bad = ~(t.abs() <= STATE_LIMIT).reshape(t.shape[0], -1).all(-1)
        if bool(bad.any()):
            rows_bad = bad.nonzero().squeeze(-1).tolist()
            raise ValueError(f"{name} of row(s) {rows_bad[:10]} is NaN, inf or beyond "
                             f"±{STATE_LIMIT:.0e}".replace("e+0", "e"))
        return t

    def _require_ready(self) -> None:
        if not self._ready:
            raise RuntimeError("call reset() (or load_state_dict()) before step()/observe()")
