"""GIFs of single episodes: run by the evaluation's episode loop, drawn by :mod:`blct.viz`.

:func:`write_episode_gif` takes a :class:`~blct.sim.simulator.DQCTSim` (the episode is
:func:`blct.worlds.run_episodes` with ``record=True``, the same loop that produces Table I's
numbers) or a Gymnasium :class:`blct.envs.single.DQCTEnv` (the
episode is the env's own ``reset``/``step``, wrappers included, drawn with its
``render_rgb``). :mod:`blct.viz.render` only draws recorded states.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from blct.sim.world import KinematicWorld
from blct.viz.render import episode_frames, write_gif
from blct.worlds import run_episodes

__all__ = ["write_episode_gif"]


def write_episode_gif(
    env_or_sim: Any,
    controller: Callable[..., Any],
    path: str | Path,
    env_index: int = 0,
    seed: int | None = None,
    max_steps: int | None = None,
    fps: float = 10,
    rays: bool = False,
    size: tuple[int, int] = (480, 480),
    every: int = 1,
    layouts: Sequence[Any] | None = None,
) -> dict[str, Any]:
    """Run one episode with ``controller`` and write it as a GIF.

    ``env_or_sim`` is either a :class:`blct.envs.single.DQCTEnv` (possibly wrapped; then
    ``controller(obs: np.ndarray) -> action`` in the env's normalised action space) or a
    :class:`~blct.sim.simulator.DQCTSim` (then ``controller(obs: Tensor (N, d), context) ->
    Tensor (N, 5)``, a batched command as in :mod:`blct.experiments.evaluate`; environment
    ``env_index`` is recorded and the simulator is reset first, with ``seed``; a controller
    that acts on the measured state, :class:`blct.controller.evaluation.EvaluateController`,
    needs the simulator's ``layouts``, as in :func:`blct.experiments.evaluate.evaluate`).
    The episode ends when it terminates or is truncated, or after ``max_steps``. The last
    frame shows the terminal state. Returns ``{"path", "frames", "steps", "metrics"}``
    (metrics: the episode's, when it ended).
    """
    from blct.envs.single import DQCTEnv
    from blct.sim.simulator import DQCTSim

    if int(every) < 1:
        raise ValueError(f"every must be a positive integer, got {every}")
    every = int(every)
    env = getattr(env_or_sim, "unwrapped", env_or_sim)
    if isinstance(env, DQCTEnv):
        frames, steps, metrics = _env_episode(env_or_sim, env, controller, seed, max_steps,
                                              rays, size, every)
    elif isinstance(env, DQCTSim):
        frames, steps, metrics = _sim_episode(env, controller, env_index, seed, max_steps,
                                              rays, size, every, layouts)
    else:
        raise TypeError(
            f"write_episode_gif needs a blct.envs.DQCTEnv or a DQCTSim, got {type(env).__name__}"
        )
    out = write_gif(frames, path, fps=fps)
    return {"path": out, "frames": len(frames), "steps": steps, "metrics": metrics}


def _sim_episode(sim: Any, controller: Callable[..., Any], env_index: int, seed: int | None,
                 max_steps: int | None, rays: bool, size: tuple[int, int], every: int,
                 layouts: Sequence[Any] | None
                 ) -> tuple[list[np.ndarray], int, dict[str, float]]:
    """Environment ``env_index``'s first episode through the evaluation's loop, drawn."""
    if not 0 <= env_index < sim.num_envs:
        raise ValueError(f"env_index must be in [0, {sim.num_envs}), got {env_index}")
    if hasattr(controller, "decide") and (layouts is None or len(layouts) != len(sim.pool)):
        raise ValueError("a measured-state controller needs the simulator's layouts=")
    limit = max_steps if max_steps is not None else sim.params.max_steps
    result = run_episodes(KinematicWorld(sim, layouts), controller, record=True, seed=seed,
                          max_steps=limit)
    final = result.final_states[env_index]
    states = result.trajectories[env_index]  # its end pose is drawn as the final frame
    states = states if final is None else states[:-1]
    metrics = result.episode_metrics[env_index]
    title = None
    if final is not None:
        outcome = next((key for key in ("success", "collision", "timeout")
                        if metrics[key] > 0), "")
        title = (f"instance {int(metrics['instance'])}   "
                 f"t = {metrics['execution_time']:.1f} s   {outcome}")
    frames = episode_frames(sim, states, env_index,
                            instance=int(metrics["instance"]) if metrics else None,
                            final_state=final, final_title=title, every=every, rays=rays,
                            size=size)
    return frames, int(result.decisions[env_index]), metrics


def _env_episode(env_or_wrapper: Any, env: Any, controller: Callable[..., Any],
                 seed: int | None, max_steps: int | None, rays: bool, size: tuple[int, int],
                 every: int) -> tuple[list[np.ndarray], int, dict[str, float]]:
    """One Gymnasium episode (the env's own step, through its wrappers), drawn by the env's
    ``render_rgb`` after every ``every``-th step and at the end."""
    obs, _ = env_or_wrapper.reset(seed=seed)
    frames = [env.render_rgb(rays=rays, size=size)]
    metrics: dict[str, float] = {}
    limit = max_steps if max_steps is not None else env.sim.params.max_steps
    steps = 0
    while steps < limit:
        obs, _, terminated, truncated, info = env_or_wrapper.step(controller(obs))
        steps += 1
        if terminated or truncated or steps % every == 0 or steps == limit:
            frames.append(env.render_rgb(rays=rays, size=size))
        if terminated or truncated:
            metrics = dict(info.get("episode_metrics", {}))
            break
    return frames, steps, metrics
