"""GIFs of planar-world episodes: rendered offscreen by MuJoCo, or top-down where no GL is.

MuJoCo renders offscreen through an OpenGL backend chosen by ``MUJOCO_GL`` before
``mujoco`` is first imported: ``egl`` (headless GPU/Mesa EGL; works on this project's
CPU machines with Mesa's EGL, and is what :func:`blct.physics.require_mujoco` selects
when there is no display), ``osmesa`` (software; needs ``libOSMesa``) or ``glfw`` (needs
a display). Where none can make a context, :func:`episode_gif` falls back to the
project's top-down renderer (:func:`blct.viz.render.render_frame`) and says so in its
result (``"renderer": "topdown"``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from blct.config import SimParams
from blct.physics.model import PlanarParams
from blct.scenarios import Layout


def _camera(mujoco: Any, layout: Layout, trail: np.ndarray) -> Any:
    """A free camera looking straight down on the walls and the trajectory."""
    walls = np.asarray(layout.walls, np.float64)
    pts = np.concatenate([walls[:, :2], trail[:, :2], np.asarray(layout.goal)[None]])
    lo, hi = pts.min(0) - 0.5, pts.max(0) + 0.5
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (*(0.5 * (lo + hi)), 0.0)
    cam.distance = 1.05 * float(max(hi - lo)) / (2 * np.tan(np.radians(45 / 2)))
    cam.elevation, cam.azimuth = -90.0, 90.0
    return cam


def mujoco_frames(layout: Layout, states: Sequence[np.ndarray], sim: SimParams | None = None,
                  planar: PlanarParams | None = None, size: int = 320) -> list[np.ndarray]:
    """MuJoCo's offscreen renderings ``(size, size, 3)`` of the team at ``states``."""
    from blct.physics.planar import PlanarTeam

    team = PlanarTeam(layout, sim, planar)
    mujoco = team.mujoco
    trail = np.asarray(states, np.float64)
    renderer = mujoco.Renderer(team.model, size, size)
    try:
        cam = _camera(mujoco, layout, trail)
        frames = []
        for st in trail:
            team.reset(st)
            renderer.update_scene(team.data, cam)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return frames


def topdown_frames(layout: Layout, states: Sequence[np.ndarray] | np.ndarray,
                   sim: SimParams | None = None, size: int = 320,
                   title: str = "MuJoCo planar") -> list[np.ndarray]:
    """The top-down renderer's frames (:func:`blct.viz.render.render_frame`) of ``states``,
    each titled ``title`` and its time."""
    from blct import scenarios
    from blct.sim.simulator import DQCTSim
    from blct.viz.render import render_frame

    holder = DQCTSim(scenarios.stack([layout]), 1, sim or SimParams(), fixed_assignment=True)
    holder.reset(seed=0)
    trail = np.asarray(states, np.float64)
    dt = holder.params.dt
    return [render_frame(holder, state=st, trail=trail[: i + 1], instance=0, size=(size, size),
                         title=f"{title}   t = {i * dt:.1f} s")
            for i, st in enumerate(trail)]


def episode_gif(layout: Layout, states: Sequence[np.ndarray] | np.ndarray, path: str | Path,
                sim: SimParams | None = None, planar: PlanarParams | None = None,
                size: int = 320, every: int = 2, renderer: str = "auto") -> dict[str, Any]:
    """Write the episode of measured ``states`` (a ``trajectories`` entry of
    :func:`blct.worlds.run_episodes`) as a GIF, every ``every``-th state and the
    last. ``renderer``: ``"mujoco"``, ``"topdown"`` or ``"auto"`` (MuJoCo, else top-down).
    Returns ``{"path", "frames", "renderer"}``."""
    from blct.viz.render import write_gif

    if renderer not in ("auto", "mujoco", "topdown"):
        raise ValueError(f"renderer must be auto, mujoco or topdown, got {renderer!r}")
    states = list(states)
    picked = states[::every] + ([states[-1]] if (len(states) - 1) % every else [])
    used = renderer
    frames: list[np.ndarray] | None = None
    if renderer in ("auto", "mujoco"):
        try:
            frames = mujoco_frames(layout, picked, sim, planar, size)
            used = "mujoco"
        except Exception:  # no GL context here (MUJOCO_GL): fall back, or say so
            if renderer == "mujoco":
                raise
    if frames is None:
        frames = topdown_frames(layout, picked, sim, size)
        used = "topdown"
    dt = (sim or SimParams()).dt
    write_gif(frames, path, fps=1.0 / (dt * every))
    return {"path": str(path), "frames": len(frames), "renderer": used}
