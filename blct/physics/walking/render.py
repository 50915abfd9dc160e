"""GIFs of walking episodes rendered by MuJoCo: the two Go1s trotting with the payload
between the corridor walls.

An episode run with ``film`` (:class:`~blct.physics.walking.episodes.WalkingTeams`) keeps
the team model's ``qpos`` every few control ticks; :func:`walking_frames` replays them in a
fresh ``MjData`` of the same model (positions only, ``mj_kinematics``: nothing is
simulated again) and renders each offscreen with a camera that follows the payload from
behind and above its direction of travel, walls made translucent so the legs stay in sight
where the camera looks over a wall, the Go1 meshes thinned for drawing
(:func:`decimate_meshes`) and no shadows: about 0.05 s a frame at 320 × 240 in Mesa's
software EGL on these 2-core machines. Each frame carries a title bar (world, scenario,
method, simulated time). :func:`walking_gif` writes the GIF, and where no GL context can
be made (:func:`blct.physics.gl_status`) falls back to the project's top-down drawing of
the measured poses (:func:`blct.physics.render.topdown_frames`), logging why and saying so
in its result (``"renderer": "topdown"``, ``"reason"``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from blct.physics.walking.team import TeamWorldParams, team_spec
from blct.scenarios import Layout

log = logging.getLogger(__name__)

#: Frame size (width, height) in pixels.
SIZE = (320, 240)
#: At most this many frames a GIF: a longer film (a 30 s timeout has 301) is thinned
#: evenly, its last frame kept, so a GIF stays a few hundred kB.
MAX_FRAMES = 150


class FollowCamera:
    """A free camera ``distance`` m from the payload, ``elevation`` degrees above the
    horizontal, behind it along the direction from the team's start to its goal (turned
    towards the payload's recent heading of travel at ``turn`` per frame)."""

    def __init__(self, mujoco: Any, start: np.ndarray, goal: np.ndarray,
                 distance: float = 3.2, elevation: float = -58.0, turn: float = 0.15) -> None:
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.distance, self.cam.elevation = distance, elevation
        d = np.asarray(goal, float)[:2] - np.asarray(start, float)[:2]
        self.azimuth = math.degrees(math.atan2(d[1], d[0]))
        self.turn = turn
        self.lookat: np.ndarray | None = None

    def follow(self, payload: np.ndarray) -> Any:
        """The camera for the payload at ``payload (3,)``."""
        target = np.array([payload[0], payload[1], 0.25])
        if self.lookat is not None:
            step = target[:2] - self.lookat[:2]
            if np.hypot(*step) > 0.02:  # the team moves: look along its travel, slowly
                heading = math.degrees(math.atan2(step[1], step[0]))
                delta = (heading - self.azimuth + 180.0) % 360.0 - 180.0
                self.azimuth += self.turn * delta
        self.lookat = target
        self.cam.lookat[:] = target
        self.cam.azimuth = self.azimuth
        return self.cam


def decimate_meshes(model: Any, cell: float = 0.006) -> int:
    """Thin ``model``'s meshes in place for drawing (vertex clustering): vertices in one
    ``cell``-sized grid cell are drawn as the cell's first vertex, faces that collapse are
    dropped (each mesh keeps its vertices; ``mesh_facenum`` shrinks). The Go1's 0.41 M
    faces become 27 k at 6 mm, alike to the eye at 320 × 240 and about eight times faster
    to draw in software GL. Only for a rendering copy of a model: its collision meshes'
    faces change too. Returns the faces kept."""
    kept = 0
    for i in range(model.nmesh):
        va, vn = int(model.mesh_vertadr[i]), int(model.mesh_vertnum[i])
        fa, fn = int(model.mesh_faceadr[i]), int(model.mesh_facenum[i])
        key = np.floor(model.mesh_vert[va:va + vn] / cell).astype(np.int64)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        rep = first[inverse.ravel()]
        faces = rep[model.mesh_face[fa:fa + fn]]
        keep = ((faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                & (faces[:, 0] != faces[:, 2]))
        k = int(keep.sum())
        for name in ("mesh_facenormal", "mesh_facetexcoord"):
            arr = getattr(model, name, None)
            if arr is not None and len(arr) == len(model.mesh_face):
                arr[fa:fa + k] = arr[fa:fa + fn][keep]
        model.mesh_face[fa:fa + k] = faces[keep]
        model.mesh_facenum[i] = k
        kept += k
    return kept


def map_camera(mujoco: Any, layout: Layout, aspect: float, elevation: float = -65.0) -> Any:
    """A fixed camera over the middle of ``layout``'s walls, ``elevation`` degrees down,
    far enough back that the walls' extent fits the frame (45° vertical field of view)."""
    walls = np.asarray(layout.walls, float)
    r = np.abs(walls[:, 3:5]).max(1, keepdims=True)
    lo, hi = (walls[:, :2] - r).min(0), (walls[:, :2] + r).max(0)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (*(0.5 * (lo + hi)), 0.0)
    half = 0.5 * max(float(hi[1] - lo[1]), float(hi[0] - lo[0]) / aspect)
    cam.distance = 1.1 * half / math.tan(math.radians(22.5))
    d = np.asarray(layout.goal, float)[:2] - np.asarray(layout.start, float)[:2]
    cam.azimuth, cam.elevation = math.degrees(math.atan2(d[1], d[0])), elevation
    return cam


def _font() -> Any:
    """DejaVu Sans 11 px where installed (Pillow's own font spaces words by 2 px), else
    Pillow's."""
    from PIL import ImageFont

    try:
        return ImageFont.truetype("DejaVuSans.ttf", 11)
    except OSError:
        return ImageFont.load_default(size=11)


def title_bar(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` with ``text`` on a dark band along its top."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(image))
    draw = ImageDraw.Draw(img)
    draw.rectangle((0, 0, img.width, 16), fill=(25, 25, 25))
    draw.text((4, 2), text, fill=(255, 255, 255), font=_font())
    return np.asarray(img)


def walking_frames(layout: Layout, qpos: Sequence[np.ndarray], params: TeamWorldParams | None
                   = None, title: str = "", dt: float = 0.1, size: tuple[int, int] = SIZE,
                   wall_alpha: float = 0.55, grid: bool = False,
                   camera: str = "follow", times: Sequence[float] | None = None
                   ) -> list[np.ndarray]:
    """MuJoCo's offscreen renderings ``(H, W, 3)`` uint8 of the team model of ``layout`` at
    each of ``qpos`` (``dt`` s apart, or at ``times``), titled ``title`` and the time;
    ``grid``: a checkered floor (shows the motion best, but a GIF of it is ~1.7 times the
    size); ``camera``: ``"follow"`` (:class:`FollowCamera`) or ``"map"`` (fixed,
    oblique, the whole map: :func:`map_camera`). Raises where no GL context can be made."""
    if camera not in ("follow", "map"):
        raise ValueError(f"camera must be follow or map, got {camera!r}")
    from blct.physics import require_mujoco

    mujoco = require_mujoco()
    p = params or TeamWorldParams()
    spec = team_spec(layout.walls, layout.start, p)
    # for the eye only (the walking world's own model is not touched): a brighter
    # headlight and, with grid, a checkered floor
    if grid:
        spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                         builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256,
                         height=256, rgb1=[0.82, 0.82, 0.80], rgb2=[0.70, 0.70, 0.68])
        spec.add_material(name="grid", texrepeat=[1, 1], texuniform=True,
                          textures=["", "grid"])
        spec.geom("floor").material = "grid"
    spec.visual.headlight.diffuse = [0.7, 0.7, 0.7]
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    model = spec.compile()
    decimate_meshes(model)
    walls = [model.geom(f"wall{i}").id for i in range(len(layout.walls))]
    model.geom_rgba[walls, 3] = wall_alpha
    data = mujoco.MjData(model)
    payload = int(model.jnt_qposadr[model.body_jntadr[model.body("payload").id]])
    width, height = size
    renderer = mujoco.Renderer(model, height, width)
    # shadows cost two thirds of a frame in software GL
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    try:
        follow = FollowCamera(mujoco, layout.start, layout.goal)
        fixed = map_camera(mujoco, layout, width / height)
        frames = []
        for k, q in enumerate(qpos):
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            cam = follow.follow(q[payload:payload + 3]) if camera == "follow" else fixed
            renderer.update_scene(data, cam)
            image = renderer.render()
            t = k * dt if times is None else times[k]
            frames.append(title_bar(image, f"{title}   t = {t:.1f} s".strip()))
    finally:
        renderer.close()
    return frames


def walking_gif(layout: Layout, qpos: Sequence[np.ndarray], states: np.ndarray,
                path: str | Path, params: TeamWorldParams | None = None, title: str = "",
                dt: float = 0.1, renderer: str = "auto",
                size: tuple[int, int] = SIZE, max_frames: int = MAX_FRAMES) -> dict[str, Any]:
    """Write the episode as a GIF: MuJoCo's frames of ``qpos`` (``dt`` s apart), or with
    ``renderer="topdown"`` — and with ``"auto"`` where no GL context can be made — the
    top-down drawing of the measured poses ``states (T + 1, 5)`` (one per decision).
    Returns ``{"path", "frames", "renderer", "reason", "seconds"}`` (``reason``: why MuJoCo
    did not draw it, ``""`` where it did). At most ``max_frames`` MuJoCo frames: a longer
    film is thinned evenly, its last frame kept."""
    import time

    from blct.config import SimParams
    from blct.physics import gl_status
    from blct.physics.render import topdown_frames
    from blct.viz.render import write_gif

    if renderer not in ("auto", "mujoco", "topdown"):
        raise ValueError(f"renderer must be auto, mujoco or topdown, got {renderer!r}")
    t0 = time.perf_counter()
    frames: list[np.ndarray] | None = None
    reason = "asked for the top-down drawing" if renderer == "topdown" else ""
    qpos = list(qpos)
    times = [k * dt for k in range(len(qpos))]
    step = max(1, math.ceil(len(qpos) / max(int(max_frames), 2)))
    if step > 1:
        keep = list(range(0, len(qpos) - 1, step)) + [len(qpos) - 1]
        qpos, times = [qpos[k] for k in keep], [times[k] for k in keep]
    if renderer != "topdown":
        ok, why = gl_status()
        if ok:
            try:
                frames = walking_frames(layout, qpos, params, title, dt, size, times=times)
            except Exception as exc:  # a context that the probe made but this one did not
                why = f"{type(exc).__name__}: {exc}"
                ok = False
        if not ok:
            if renderer == "mujoco":
                raise RuntimeError(f"MuJoCo cannot render here: {why}")
            reason = f"no GL context ({why})"
            log.warning("walking GIF %s drawn top-down: %s", path, reason)
    used = "mujoco"
    fps = 1.0 / (dt * step)
    if frames is None:
        used = "topdown"
        frames = topdown_frames(layout, states, SimParams(), max(size),
                                title=f"{title} (top-down)".strip())
        fps = 1.0 / SimParams().dt
    write_gif(frames, path, fps=fps)
    return {"path": str(path), "frames": len(frames), "renderer": used, "reason": reason,
            "seconds": time.perf_counter() - t0}
