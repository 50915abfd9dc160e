"""Top-down rendering of DQCT states (matplotlib Agg, no display needed) and GIFs.

:func:`render_frame` draws environment ``env_index`` of a :class:`~blct.sim.simulator.DQCTSim`:
walls
(grey), the payload (brown), both robots as oriented boxes with heading arrows (robot 1
blue, robot 2 orange), the rigid link, the goal with its tolerance circle, optionally the
range rays and the payload's trail, with the view fitted to the map.
:func:`episode_frames` draws a recorded episode (the evaluation's ``record=True`` states and
final pose) and :func:`write_gif` writes frames with imageio. This module only draws: the
simulator is read (its maps, parameters and current state), never stepped; an episode
to render is run by the evaluation's loop (:func:`blct.experiments.gifs.write_episode_gif`).

Every frame draws on a fresh :class:`matplotlib.figure.Figure` with its own Agg canvas
(no ``pyplot``, no global state), so rendering works headless and from any thread.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np
import torch
from torch import Tensor

from blct.model.kinematics import team_boxes
from blct.model.rays import cast_rays

if TYPE_CHECKING:
    from blct.sim.simulator import DQCTSim

__all__ = ["render_frame", "episode_frames", "write_gif"]

WALL_COLOUR = "#8c8c8c"
PAYLOAD_COLOUR = "#a0522d"
ROBOT_COLOURS = ("#1f77b4", "#ff7f0e")
GOAL_COLOUR = "#2ca02c"
RAY_COLOUR = "#d62728"
TRAIL_COLOUR = "#9467bd"


def _corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``(..., 4, 2)`` of boxes ``(..., 5)`` (CCW, as :func:`geometry.box_corners`)."""
    c, s = np.cos(boxes[..., 2:3]), np.sin(boxes[..., 2:3])
    lx = boxes[..., 3:4] * np.array([1.0, -1.0, -1.0, 1.0])
    ly = boxes[..., 4:5] * np.array([1.0, 1.0, -1.0, -1.0])
    x = boxes[..., 0:1] + c * lx - s * ly
    y = boxes[..., 1:2] + s * lx + c * ly
    return np.stack([x, y], -1)


def _field(sim: DQCTSim, name: str) -> Tensor:
    """A per-environment field the simulator allocates at run time (``index``, ``steps``)."""
    return cast(Tensor, getattr(sim, name))


def _view(walls: np.ndarray, points: np.ndarray, margin: float = 0.3) -> tuple[float, ...]:
    pts = np.concatenate([_corners(walls).reshape(-1, 2), points.reshape(-1, 2)], 0)
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _ray_segments(sim: DQCTSim, state: Tensor, walls: Tensor, mask: Tensor) -> np.ndarray:
    """``(R, 2, 2)`` start and end points of every range ray of one state ``(1, 5)``."""
    bodies = team_boxes(state, sim.params.team)  # (1, 3, 5)
    body = sim.ray_dirs[:, 0].long()
    origin = bodies[:, body, :2]
    angle = bodies[:, body, 2] + sim.ray_dirs[:, 1]
    dirs = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    t = cast_rays(origin, dirs, walls, mask, sim.params.ray_range)  # (1, R)
    end = origin + t[..., None] * dirs
    return torch.stack([origin, end], -2)[0].detach().cpu().double().numpy()



def render_frame(
    sim: DQCTSim,
    env_index: int = 0,
    trail: np.ndarray | None = None,
    rays: bool = False,
    size: tuple[int, int] = (480, 480),
    state: np.ndarray | Tensor | None = None,
    instance: int | None = None,
    title: str | None = None,
) -> np.ndarray:
    """An RGB image ``(H, W, 3)`` uint8 of environment ``env_index`` of ``sim``.

    Args:
        sim: the simulator.
        env_index: which of its environments to draw.
        trail: optional ``(T, ≥2)`` payload positions (first two columns are used).
        rays: draw the range rays of the observation.
        size: ``(width, height)`` in pixels.
        state: draw this state ``(5,)`` instead of the environment's current one (e.g. the
            terminal state of an episode the simulator has already reset).
        instance: pool instance whose map to draw (default: the environment's current one).
        title: text in the top-left corner (default: instance and simulated time).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Polygon

    if not 0 <= env_index < sim.num_envs:
        raise ValueError(f"env_index must be in [0, {sim.num_envs}), got {env_index}")
    width, height = (int(v) for v in size)
    if width < 16 or height < 16:
        raise ValueError(f"size must be at least 16 × 16 pixels, got {size}")
    k = int(_field(sim, "index")[env_index]) if instance is None else int(instance)
    if state is None:
        st = sim.state[env_index : env_index + 1]
    else:
        st = torch.as_tensor(state, dtype=sim.dtype, device=sim.device).reshape(1, 5)
    walls_t, mask_t = sim.pool.walls[k : k + 1], sim.pool.wall_mask[k : k + 1]
    walls = walls_t[0][mask_t[0]].detach().cpu().double().numpy()
    goal = sim.pool.goal[k].detach().cpu().double().numpy()
    start = sim.pool.start[k, :2].detach().cpu().double().numpy()
    bodies = team_boxes(st, sim.params.team)[0].detach().cpu().double().numpy()  # (3, 5)

    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_axis_off()
    for corners in _corners(walls):
        ax.add_patch(Polygon(corners, closed=True, facecolor=WALL_COLOUR, edgecolor="none"))
    tol = sim.params.goal_tolerance
    ax.add_patch(Circle((float(goal[0]), float(goal[1])), tol, facecolor=GOAL_COLOUR, alpha=0.25,
                        edgecolor=GOAL_COLOUR))
    ax.plot([goal[0]], [goal[1]], marker="x", color=GOAL_COLOUR, markersize=8)
    if trail is not None:
        tr = np.asarray(trail, dtype=np.float64)
        if tr.ndim != 2 or tr.shape[1] < 2:
            raise ValueError(f"trail must have shape (T, >=2), got {tr.shape}")
        ax.plot(tr[:, 0], tr[:, 1], color=TRAIL_COLOUR, linewidth=1.5, alpha=0.8)
    if rays:
        for (x0, y0), (x1, y1) in _ray_segments(sim, st, walls_t, mask_t):
            ax.plot([x0, x1], [y0, y1], color=RAY_COLOUR, linewidth=0.6, alpha=0.5)
            ax.plot([x1], [y1], marker=".", color=RAY_COLOUR, markersize=2)
    ax.plot(bodies[1:, 0], bodies[1:, 1], color="black", linewidth=1.0, linestyle="--")
    payload, robots = _corners(bodies[0]), _corners(bodies[1:])
    ax.add_patch(Polygon(payload, closed=True, facecolor=PAYLOAD_COLOUR, edgecolor="black",
                         linewidth=0.8, alpha=0.9))
    arrow = 0.6 * sim.params.team.robot_length
    for box, corners, colour in zip(bodies[1:], robots, ROBOT_COLOURS):
        ax.add_patch(Polygon(corners, closed=True, facecolor=colour, edgecolor="black",
                             linewidth=0.8, alpha=0.75))
        ax.arrow(box[0], box[1], arrow * math.cos(box[2]), arrow * math.sin(box[2]),
                 width=0.02, head_width=0.09, head_length=0.09, length_includes_head=True,
                 color="black")
    x0, x1, y0, y1 = _view(walls, np.stack([goal, start, *bodies[:, :2]]))
    # Equal scale on both axes: widen the narrower range to the frame's aspect ratio.
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    span = max((x1 - x0) / width, (y1 - y0) / height)
    ax.set_xlim(cx - 0.5 * span * width, cx + 0.5 * span * width)
    ax.set_ylim(cy - 0.5 * span * height, cy + 0.5 * span * height)
    if title is None:
        t = float(_field(sim, "steps")[env_index]) * sim.params.dt if state is None else None
        title = f"instance {k}" + (f"   t = {t:.1f} s" if t is not None else "")
    ax.text(0.01, 0.99, title, transform=ax.transAxes, ha="left", va="top", fontsize=9)
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    if image.shape[:2] != (height, width):  # rounding of figsize·dpi; pad or crop to size
        out = np.full((height, width, 3), 255, dtype=np.uint8)
        h, w = min(height, image.shape[0]), min(width, image.shape[1])
        out[:h, :w] = image[:h, :w]
        image = out
    return image


def write_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 10) -> Path:
    """Write RGB frames ``(H, W, 3)`` uint8 as a looping GIF; returns the path."""
    import imageio.v3 as iio

    frames = [np.asarray(f) for f in frames]
    if len(frames) == 0:
        raise ValueError("write_gif needs at least one frame")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    shapes = {f.shape for f in frames}
    if len(shapes) != 1 or frames[0].ndim != 3 or frames[0].shape[2] != 3:
        raise ValueError(f"frames must all have one shape (H, W, 3), got {sorted(shapes)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack(frames).astype(np.uint8), extension=".gif",
                duration=1000.0 / fps, loop=0)
    return path


def episode_frames(
    sim: DQCTSim,
    states: np.ndarray,
    env_index: int = 0,
    instance: int | None = None,
    final_state: np.ndarray | None = None,
    final_title: str | None = None,
    every: int = 1,
    rays: bool = False,
    size: tuple[int, int] = (480, 480),
) -> list[np.ndarray]:
    """Frames of one recorded episode of environment ``env_index`` of ``sim`` (its map and
    parameters are read, nothing is stepped): ``states`` ``(T, 5)`` from the episode's
    start, every ``every``-th drawn, then ``final_state`` (the pose it ended in, titled
    ``final_title``) or, for an episode that did not end, its last state. Titles give the
    instance (default the environment's current one) and the simulated time."""
    states = np.asarray(states)
    k = int(_field(sim, "index")[env_index]) if instance is None else int(instance)
    dt = sim.params.dt
    trail = states[:, :2].astype(np.float64)
    frames = []
    for j, st in enumerate(states):
        if j % every == 0 or (final_state is None and j == len(states) - 1):
            t = float(j) * dt
            frames.append(render_frame(sim, env_index, trail[: j + 1], rays, size, state=st,
                                       instance=k, title=f"instance {k}   t = {t:.1f} s"))
    if final_state is not None:
        end = np.concatenate([trail, np.asarray(final_state)[None, :2].astype(np.float64)])
        frames.append(render_frame(sim, env_index, end, rays, size, state=final_state,
                                   instance=k, title=final_title))
    return frames
