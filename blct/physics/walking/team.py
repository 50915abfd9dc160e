"""Two walking Go1s carrying the payload among a layout's walls: the model and the team.

The model (:func:`team_spec`): the floor, the walls of a :class:`~blct.scenarios.Layout` as
static boxes, two Go1s (``r1_``, ``r2_``; :mod:`.model`) placed as the team's start state
puts them (robot 1 at ``x_p + L/2·e(θ_p)``, robot 2 at ``x_p − L/2·e(θ_p)``, headings ψ₁,
ψ₂), and the payload — a 1.143 × 0.102 × 0.02 m board of 2 kg, the paper's wooden one —
held on a post on each robot's back by a **ball joint** (a MuJoCo ``connect`` equality,
which leaves every rotation free; the board hangs just below the joints' line, so its
roll about that line is a damped pendulum, not a free spin). Contacts: robots and payload
collide with the walls (a contact is a collision), the payload does not touch the robots
or the floor.

:class:`WalkingTeam` is one team on one layout: its reset, measured state, collision test
and the split of a team command into the robots' own-frame commands. Its 10 Hz closed
loop is :mod:`.episodes`'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from blct.config import TeamParams
from blct.model import kinematics
from blct.physics import require_mujoco
from blct.physics.walking.clearance import WallClearance
from blct.physics.walking.model import JointPD, add_floor, attach_robot
from blct.physics.walking.trot import TrotParams
from blct.physics.walking.world import WalkingWorld, read_state


@dataclass(frozen=True)
class TeamWorldParams:
    """The walking team's world (SI units)."""

    team: TeamParams = field(default_factory=TeamParams)
    payload_mass: float = 2.0  # kg, the paper's wooden payload
    payload_thickness: float = 0.02  # m
    mount_height: float = 0.10  # ball joints above the trunk origin (m)
    wall_height: float = 0.6  # m: above the payload, so the board cannot pass over a wall
    timestep: float = 0.002
    control_dt: float = 0.01  # trot controller period (s)
    decision_dt: float = 0.1  # the team's 10 Hz
    min_height: float = 0.15  # a trunk below this is a fall (m)
    max_tilt: float = 0.8  # a trunk tilted beyond this is a fall (rad)
    pd: JointPD = field(default_factory=JointPD)
    # what counts as a collision: "all" (any robot geom, legs included, or the payload
    # touches a wall: the rule) or "body" (only the trunks and the payload: the
    # parts the kinematic world's 0.65 × 0.30 m footprint stands for; a leg brushing a
    # wall is then left to the physics)
    collision: str = "all"
    trot: TrotParams | None = None  # None: TrotParams() carrying half the payload


def _wall_bits() -> dict[str, int]:
    # robots and floor: bit 1; payload: bit 2; walls collide with both
    return {"contype": 2, "conaffinity": 3}


def team_spec(walls: np.ndarray, start: np.ndarray, p: TeamWorldParams = TeamWorldParams()):
    """The MuJoCo spec of the team at ``start (5,)`` among ``walls (W, 5)`` (see module doc)."""
    mujoco = require_mujoco()
    spec = mujoco.MjSpec()
    spec.option.timestep = p.timestep
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 100
    add_floor(spec)
    for i, (cx, cy, th, hx, hy) in enumerate(np.asarray(walls, dtype=float)):
        spec.worldbody.add_geom(
            name=f"wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[cx, cy, p.wall_height / 2], quat=_yaw_quat(th),
            size=[hx, hy, p.wall_height / 2], rgba=[0.55, 0.45, 0.4, 1], **_wall_bits())
    x, y, th, psi1, psi2 = np.asarray(start, dtype=float)
    half = 0.5 * p.team.link_length
    e = np.array([math.cos(th), math.sin(th)])
    trot = p.trot or TrotParams()
    z0 = trot.height + 0.023 + 0.005
    attach_robot(spec, "r1_", (x + half * e[0], y + half * e[1], z0), psi1, p.pd)
    attach_robot(spec, "r2_", (x - half * e[0], y - half * e[1], z0), psi2, p.pd)
    for r in ("r1_", "r2_"):
        trunk = spec.body(f"{r}trunk")
        trunk.add_site(name=f"{r}mount", pos=[0, 0, p.mount_height], size=[0.01, 0, 0])
        post = 0.5 * p.mount_height - 0.03
        trunk.add_geom(name=f"{r}post", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                       pos=[0, 0, post + 0.06], size=[0.012, post, 0], mass=0.0,
                       contype=0, conaffinity=0, rgba=[0.3, 0.3, 0.3, 1])
    zc = z0 + p.mount_height - p.payload_thickness / 2 - 0.001
    body = spec.worldbody.add_body(name="payload", pos=[x, y, zc], quat=_yaw_quat(th))
    body.add_freejoint(name="payload_free")
    size = [p.team.payload_length / 2, p.team.payload_width / 2, p.payload_thickness / 2]
    body.add_geom(name="payload", type=mujoco.mjtGeom.mjGEOM_BOX, size=size,
                  mass=p.payload_mass, contype=2, conaffinity=2, rgba=[0.8, 0.6, 0.3, 1])
    top = p.payload_thickness / 2 + 0.001
    for r, sign in (("r1_", 1.0), ("r2_", -1.0)):
        body.add_site(name=f"payload_{r}joint", pos=[sign * half, 0, top], size=[0.01, 0, 0])
        spec.add_equality(type=mujoco.mjtEq.mjEQ_CONNECT, name1=f"payload_{r}joint",
                          name2=f"{r}mount", objtype=mujoco.mjtObj.mjOBJ_SITE,
                          solref=[0.005, 1.0])
    return spec


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


class WalkingTeam:
    """The team's walking world for one layout (see the module docstring)."""

    def __init__(self, walls: np.ndarray, start: np.ndarray,
                 params: TeamWorldParams = TeamWorldParams()) -> None:
        mujoco = require_mujoco()
        self.params = params
        self.start = np.asarray(start, dtype=float)
        self.walls = np.asarray(walls, dtype=float)
        self.model = team_spec(walls, start, params).compile()
        trot = params.trot or TrotParams(support_mass=TrotParams().support_mass
                                         + params.payload_mass / 2, kp=params.pd.kp)
        self.world = WalkingWorld(self.model, ("r1_", "r2_"), trot, params.control_dt)
        self.data = self.world.data
        m = self.model
        self.payload = m.body("payload").id
        self.payload_qpos = int(m.jnt_qposadr[m.body_jntadr[self.payload]])
        self.sites = [(m.site(f"payload_{r}joint").id, m.site(f"{r}mount").id)
                      for r in ("r1_", "r2_")]
        wall_list = [m.geom(f"wall{i}").id for i in range(len(walls))]
        walls_ids = set(wall_list)
        if params.collision not in ("all", "body"):
            raise ValueError(f"TeamWorldParams.collision must be 'all' or 'body', got "
                             f"{params.collision!r}")
        movers = {m.geom("payload").id}
        for h in self.world.handles:
            movers.update(int(g) for g in h.geoms if params.collision == "all"
                          or m.geom_bodyid[g] == h.trunk)
        self._walls, self._movers = walls_ids, movers
        every = {m.geom("payload").id} | {int(g) for h in self.world.handles for g in h.geoms}
        #: the smallest distance of any robot geom or the payload to a wall, now (m)
        self.clearance = WallClearance(m, sorted(every), wall_list, self.walls)
        self.touched = ""
        self._mujoco = mujoco

    def reset(self) -> None:
        """Back to the start: robots standing, payload on their backs, settled 0.3 s."""
        mujoco = self._mujoco
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        poses = np.array([[*self.data.xpos[h.trunk][:2],
                           read_state(self.model, self.data, h).yaw]
                          for h in self.world.handles])
        self.world.reset(poses, settle=0.3)

    def state(self) -> np.ndarray:
        """The team's measured state ``(x_p, y_p, θ_p, ψ₁, ψ₂)``."""
        q = self.data.qpos[self.payload_qpos:self.payload_qpos + 7]
        w, x, y, z = q[3:7]
        # heading of the payload's long (x) axis in the plane
        ax = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)])
        th = math.atan2(ax[1], ax[0])
        s = self.world.states()
        return np.array([q[0], q[1], th, s[0].yaw, s[1].yaw])

    def in_collision(self) -> bool:
        """Whether any robot or payload geom touches a wall now (:attr:`touched` names the
        body that did)."""
        d = self.data
        for c in d.contact[:d.ncon]:
            a, b = int(c.geom1), int(c.geom2)
            if a in self._walls and b in self._movers:
                a, b = b, a
            if a in self._movers and b in self._walls:
                self.touched = self.model.body(int(self.model.geom_bodyid[a])).name
                return True
        return False

    def link_error(self) -> float:
        """Largest distance between a ball joint's two halves (m)."""
        x = self.data.site_xpos
        return max(float(np.linalg.norm(x[a] - x[b])) for a, b in self.sites)

    def robot_commands(self, state: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Each robot's own-frame (v_x, v_y, ω) ``(2, 3)`` of the team command ``z``."""
        import torch

        st = torch.as_tensor(state, dtype=torch.float64)[None]
        zz = torch.as_tensor(z, dtype=torch.float64)[None]
        v = kinematics.robot_frame_velocities(st, zz, self.params.team.link_length)[0]
        out = np.zeros((2, 3))
        out[:, :2] = v.numpy()
        out[:, 2] = np.asarray(z, dtype=float)[3:5]
        return out

    def saturate(self, state: np.ndarray, z: np.ndarray, omega_payload_max: float) -> np.ndarray:
        """The command scaled into the robots' limits (:func:`blct.model.kinematics.saturate`)."""
        import torch

        st = torch.as_tensor(state, dtype=torch.float64)[None]
        zz = torch.as_tensor(z, dtype=torch.float64)[None]
        return kinematics.saturate(st, zz, self.params.team, omega_payload_max)[0].numpy()
