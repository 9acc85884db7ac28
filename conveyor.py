"""The MuJoCo conveyor world and its teleoperators (paper Sec. 3.1).

The paper's demonstrations come from a teleoperated real robot: red packages (targets) and white
packages (distractors) ride a conveyor past a 7-DoF arm, which waits, grasps a red package, puts it
into a blue basket and returns home (WAIT -> ACT -> RELEASE -> RETURN_HOME). This file builds that
world and the operators that solve it; it imports nothing of the project (data.py records its
episodes, simulate.py runs trained policies in it):

  * WorldConfig, build_mjcf    the scene as an MJCF string (primitive geoms only)
  * ConveyorWorld              reset(seed) / step(action) at 10 Hz, two cameras, per-frame 2D boxes, events
  * Teleoperator               the scripted operator: IK (damped least squares), one cycle per
                               episode, its own phase logged (to validate data.py's labels)
  * HumanTeleoperator          the default operator: the scripted one with a human's per-episode
                               style, pace, pauses and curved paths
  * run_expert_episode         one teleoperated episode, optionally recorded
  * TASK, MIXTURE              the evaluated task, and the tasks of the base policy's pretraining
                               mixture (never the red package into the basket)

Usage:
    world = ConveyorWorld(WorldConfig())
    result = run_expert_episode(world, seed=0, record=True)   # python simulate.py --policy expert

Conventions: action = 7 joint targets (rad) + hand command (0 open, 1 close); state = 7 joint
positions (rad) + hand closure (0 open .. 1 fully closed). The package is carried by an explicit
weld that the hand command toggles when the package is between the fingers (never teleported);
the belt carries unheld packages at its speed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering without a display

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

PHASES = ("WAIT", "ACT", "RELEASE", "RETURN_HOME")  # the task's phase vocabulary Z, index = label z (Eq. 9)
N_JOINTS = 7  # arm joints: action = 7 joint targets + hand command, state = 7 joints + hand
ACTION_WIDTH = N_JOINTS + 1  # width of an action: 7 joint targets + the hand command, the last dimension
STATE_WIDTH = N_JOINTS + 1  # width of the robot state (ConveyorWorld.state): 7 joint positions + the hand closure
INSTRUCTION = "pick up the red package from the conveyor and put it in the blue basket"

# Franka-Panda-like kinematics: modified DH parameters (a_{i-1}, d_i, alpha_{i-1}) and joint
# limits from the public Panda specification. The flange sits d = 0.107 past joint 7.
PANDA_DH = (  # joints 1-4, then 5-7
    *((0.0, 0.333, 0.0), (0.0, 0.0, -np.pi / 2), (0.0, 0.316, np.pi / 2), (0.0825, 0.0, np.pi / 2)),
    *((-0.0825, 0.384, -np.pi / 2), (0.0, 0.0, np.pi / 2), (0.088, 0.0, np.pi / 2)),
)
PANDA_FLANGE = 0.107
JOINT_LIMITS = np.array(  # (7, 2) lower and upper limit of each joint (rad): joints 1-4, then 5-7
    [(-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698)]
    + [(-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973)]
)
FINGER_OPEN = 0.04  # finger travel per side (m) when open
COLORS = dict(red="0.85 0.08 0.08 1", white="0.93 0.93 0.93 1", green="0.1 0.62 0.2 1", yellow="0.95 0.78 0.1 1")
COLORS["blue"] = "0.15 0.3 0.85 1"  # in no dataset: diagnose.py's recoloured distractors


class SimulationError(RuntimeError):
    """A world that cannot be built or rendered, or an action that cannot be applied."""


@dataclass
class WorldConfig:
    """Everything that defines the conveyor world. Two runs with equal configs and seeds are
    bit-identical."""

    image_size: int = 64  # head and wrist images are image_size x image_size RGB
    control_hz: float = 10.0  # policy / teleoperator rate (the paper's data: 10 Hz)
    physics_dt: float = 0.005  # MuJoCo timestep; control_hz * physics_dt * substeps = 1
    belt_speed: tuple = (0.05, 0.09)  # per-episode belt speed range (m/s)
    belt_x: float = 0.55  # belt centre line, distance in front of the robot (m)
    belt_half_width: float = 0.10
    belt_top: float = 0.06  # belt surface height above the table (m)
    package_half: tuple = (0.03, 0.03, 0.025)  # package half extents (m)
    lateral_jitter: float = 0.04  # packages ride at belt_x +- this (m)
    n_distractors: tuple = (1, 4)  # white packages per episode, inclusive range
    red_wait: tuple = (2.5, 5.5)  # seconds until the red package becomes actionable
    actionable_y: float = -0.30  # the red package is actionable past this belt position
    basket_pos: tuple = (0.15, 0.50)  # basket centre on the table (m)
    basket_half: float = 0.10  # inner half width of the basket (m)
    max_frames: int = 250  # an episode is cut after this many control frames
    colors: tuple = ("red", "white", "white", "white", "white")  # package k's colour (COLORS); 0 is the target
    instruction: str = INSTRUCTION  # the instruction every observation carries

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.control_hz * self.physics_dt)))


# ---- The scene, written as MJCF -------------------------------------------------------------------


def _xyaxes(forward, up) -> str:
    """MJCF camera orientation looking along `forward` (cameras look down their -z axis)."""
    f = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return " ".join(f"{v:.5f}" for v in (*x, *y))


def _vec(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


HAND_QUAT = _vec((np.cos(-np.pi / 8), 0, 0, np.sin(-np.pi / 8)))  # the hand turned -45 degrees about z


def _arm_mjcf() -> str:
    """The 7-DoF arm: one body per DH frame, capsule links between joint origins, joint
    housings as cylinders, and a two-finger hand at the flange."""
    # Modified DH: T_i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i); then the flange.
    origins = [(a, -np.sin(alpha) * d, np.cos(alpha) * d) for a, d, alpha in PANDA_DH] + [(0.0, 0.0, PANDA_FLANGE)]
    bodies = []
    for i, (_, _, alpha) in enumerate(PANDA_DH):
        quat = (np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0)
        lo, hi = JOINT_LIMITS[i]
        color = "0.92 0.92 0.92 1" if i % 2 == 0 else "0.8 0.8 0.82 1"
        link = ""
        nxt = origins[i + 1]  # the next joint's origin (after joint 7: the flange)
        if np.linalg.norm(nxt) > 1e-6:
            link = f'<geom class="link" type="capsule" size="0.045" fromto="0 0 0 {_vec(nxt)}" rgba="{color}"/>'
        if i == 0:  # the column from the base up to joint 2
            link += '<geom class="link" type="capsule" size="0.05" fromto="0 0 -0.2 0 0 0" rgba="0.92 0.92 0.92 1"/>'
        bodies.append(
            f'<body name="link{i + 1}" pos="{_vec(origins[i])}" quat="{_vec(quat)}" gravcomp="1">'
            f'<joint name="joint{i + 1}" axis="0 0 1" range="{lo} {hi}" armature="0.1" damping="1"/>'
            f'<geom class="link" type="cylinder" size="0.05 0.055" rgba="0.25 0.25 0.28 1"/>{link}'
        )
    hand = f"""
      <body name="hand" pos="0 0 {PANDA_FLANGE}" quat="{HAND_QUAT}" gravcomp="1">
        <geom class="link" type="cylinder" size="0.04 0.01" pos="0 0 0.01" rgba="0.25 0.25 0.28 1"/>
        <geom class="link" type="box" size="0.022 0.095 0.022" pos="0 0 0.037" rgba="0.95 0.95 0.95 1"/>
        <site name="tcp" pos="0 0 0.1034" size="0.005" rgba="1 0 0 0"/>
        <camera name="wrist" pos="0.075 0 0.04" xyaxes="{_xyaxes((-0.06, 0, 0.15), (1, 0, 0))}" fovy="80"/>
        <body name="finger_left" pos="0 0 0.0584" gravcomp="1">
          <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" armature="0.01" damping="2"/>
          <geom class="link" type="box" size="0.009 0.008 0.027" pos="0 0.008 0.028" rgba="0.2 0.2 0.22 1"/>
        </body>
        <body name="finger_right" pos="0 0 0.0584" gravcomp="1">
          <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" armature="0.01" damping="2"/>
          <geom class="link" type="box" size="0.009 0.008 0.027" pos="0 -0.008 0.028" rgba="0.2 0.2 0.22 1"/>
        </body>
      </body>"""
    return "".join(bodies) + hand + "</body>" * len(PANDA_DH)


def build_mjcf(cfg: WorldConfig, n_packages: int) -> str:
    """The whole scene. Packages are free bodies coloured by cfg.colors (the task's: package 0
    red, the rest white). Each package has an (inactive) weld to the hand that the world switches
    on when it is grasped."""
    hx, hy, hz = cfg.package_half
    (bx, by), b, wall = cfg.basket_pos, cfg.basket_half, 0.008
    packages, welds = [], []
    for k in range(n_packages):
        rgba = COLORS[cfg.colors[k]]
        # Parked below the table until reset() places them on the belt.
        packages.append(
            f'<body name="package{k}" pos="{-2.0 - 0.2 * k} 0 -0.5"><freejoint name="package{k}"/>'
            f'<geom name="package{k}" type="box" size="{hx} {hy} {hz}" rgba="{rgba}" mass="0.08" '
            f'friction="1.0 0.01 0.001"/></body>'
        )
        welds.append(f'<weld name="grasp{k}" body1="hand" body2="package{k}" active="false"/>')
    belt_len, belt_cy = 1.8, -0.5  # half length and centre (y) of the belt (m)
    walls = "".join(
        f'<geom class="basket" type="box" size="{sx} {sy} 0.05" pos="{px} {py} 0.05"/>'
        for sx, sy, px, py in (
            (wall, b + wall, bx - b - wall, by),
            (wall, b + wall, bx + b + wall, by),
            (b, wall, bx, by - b - wall),
            (b, wall, bx, by + b + wall),
        )
    )
    arm = "".join(
        f'<position name="act{i + 1}" joint="joint{i + 1}" ctrlrange="{lo} {hi}"/>'
        for i, (lo, hi) in enumerate(JOINT_LIMITS)
    )
    return f"""
<mujoco model="conveyor">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.physics_dt}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="4" numquads="1"/>
    <global offwidth="{max(cfg.image_size, 640)}" offheight="{max(cfg.image_size, 480)}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  <default>
    <default class="link"><geom contype="0" conaffinity="0" density="600"/></default>
    <default class="basket"><geom rgba="0.12 0.3 0.85 1" friction="1 0.01 0.001"/></default>
    <position kp="2500" kv="120"/>
  </default>
  <worldbody>
    <light pos="0.3 0 2.0" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="4 4 0.1" rgba="0.35 0.36 0.38 1"/>
    <geom name="table" type="box" pos="0.3 0.05 -0.02" size="0.75 1.1 0.02" rgba="0.62 0.5 0.38 1"/>
    <geom name="belt" type="box" pos="{cfg.belt_x} {belt_cy} {cfg.belt_top / 2}"
          size="{cfg.belt_half_width} {belt_len} {cfg.belt_top / 2}" rgba="0.15 0.15 0.16 1" condim="1" priority="1"/>
    <geom name="rail_a" type="box" pos="{cfg.belt_x - cfg.belt_half_width - 0.01} {belt_cy} {cfg.belt_top / 2 + 0.01}"
          size="0.01 {belt_len} {cfg.belt_top / 2 + 0.01}" rgba="0.55 0.56 0.6 1"/>
    <geom name="rail_b" type="box" pos="{cfg.belt_x + cfg.belt_half_width + 0.01} {belt_cy} {cfg.belt_top / 2 + 0.01}"
          size="0.01 {belt_len} {cfg.belt_top / 2 + 0.01}" rgba="0.55 0.56 0.6 1"/>
    <body name="basket">
      <geom class="basket" type="box" size="{b + 2 * wall} {b + 2 * wall} 0.004" pos="{bx} {by} 0.004"/>
      {walls}
    </body>
    <camera name="head" pos="-0.05 0.0 1.35" xyaxes="{_xyaxes((0.62, 0.08, -1.35), (0, 0, 1))}" fovy="58"/>
    <body name="base" pos="0 0 0">
      <geom class="link" type="cylinder" size="0.07 0.03" pos="0 0 0.03" rgba="0.25 0.25 0.28 1"/>
      {_arm_mjcf()}
    </body>
    {"".join(packages)}
  </worldbody>
  <equality>
    <joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0"/>
    {"".join(welds)}
  </equality>
  <actuator>
    {arm}
    <position name="hand" joint="finger_left" ctrlrange="0 {FINGER_OPEN}" kp="300" kv="20"/>
  </actuator>
</mujoco>"""


# ---- The world ------------------------------------------------------------------------------------


@dataclass
class Episode:
    """The random draw that makes one episode (all from `seed`)."""

    seed: int
    belt_speed: float
    package_start: np.ndarray  # (K, 2) x, y of each package at t = 0; row 0 is the red one


class ConveyorWorld:
    """The conveyor task at `control_hz`. Observations are dicts with ``head`` and ``wrist``
    (S, S, 3) uint8 images, ``state`` (8,) float32 and ``instruction``."""

    MAX_PACKAGES = 5

    def __init__(self, cfg: WorldConfig | None = None, render: bool = True, share_renderer=None):
        """share_renderer: a ConveyorWorld of the same config whose renderer (one GL context) this world
        draws with too; the scene's geometry is the same, so the images are."""
        self.cfg = cfg or WorldConfig()
        if share_renderer is not None and share_renderer.cfg != self.cfg:
            raise SimulationError("a shared renderer needs worlds of the same WorldConfig")
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.cfg, self.MAX_PACKAGES))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(f"joint{i + 1}").id] for i in range(7)])
        self.finger_qpos = m.jnt_qposadr[m.joint("finger_left").id]
        self.pkg_qpos = np.array([m.jnt_qposadr[m.joint(f"package{k}").id] for k in range(self.MAX_PACKAGES)])
        self.pkg_dof = np.array([m.jnt_dofadr[m.joint(f"package{k}").id] for k in range(self.MAX_PACKAGES)])
        self.pkg_body = np.array([m.body(f"package{k}").id for k in range(self.MAX_PACKAGES)])
        self.weld_ids = np.array([m.equality(f"grasp{k}").id for k in range(self.MAX_PACKAGES)])
        self.hand_body = m.body("hand").id
        self.tcp_site = m.site("tcp").id
        self.hand_actuator = m.actuator("hand").id
        self._annotation_geoms = self._group_geoms()
        if share_renderer is not None:
            self.renderer = share_renderer.renderer
        else:
            self.renderer = _make_renderer(m, self.cfg.image_size) if render else None
        self.episode: Episode | None = None

    # -- geometry groups for the box annotations -------------------------------------------
    def _group_geoms(self) -> dict:
        m = self.model
        hand = {m.body(n).id for n in ("hand", "finger_left", "finger_right")}
        bodies = {  # the geoms of these bodies make each group's box
            "basket": {m.body("basket").id},
            "arm": hand | {m.body(f"link{i + 1}").id for i in range(7)},
            "gripper": hand,
        }
        groups = {name: [g for g in range(m.ngeom) if m.geom_bodyid[g] in ids] for name, ids in bodies.items()}
        return groups | {f"package{k}": [m.geom(f"package{k}").id] for k in range(self.MAX_PACKAGES)}

    # -- episode sampling ----------------------------------------------------------------
    def sample_episode(self, seed: int) -> Episode:
        """Belt speed, red package timing and distractors, drawn from `seed` alone."""
        cfg, rng = self.cfg, np.random.default_rng(seed)
        v = rng.uniform(*cfg.belt_speed)
        ys = [cfg.actionable_y - v * rng.uniform(*cfg.red_wait)]  # the red one reaches the line in red_wait s
        n_white = rng.integers(cfg.n_distractors[0], cfg.n_distractors[1] + 1)
        tries = 0
        while len(ys) < 1 + n_white and tries < 200:  # white packages, spaced from all others
            tries += 1
            y = rng.uniform(-1.9, 0.5)
            if all(abs(y - other) > 0.16 for other in ys):
                ys.append(y)
        xs = cfg.belt_x + rng.uniform(-cfg.lateral_jitter, cfg.lateral_jitter, size=len(ys))
        return Episode(seed=seed, belt_speed=float(v), package_start=np.stack([xs, ys], 1))

    def reset(self, seed: int) -> dict:
        """Start episode `seed`: arm at home, hand open, packages on the belt."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.episode = ep = self.sample_episode(seed)
        d.qpos[self.arm_qpos] = HOME_Q
        d.ctrl[:7] = HOME_Q
        d.qpos[self.finger_qpos : self.finger_qpos + 2] = FINGER_OPEN
        d.ctrl[self.hand_actuator] = FINGER_OPEN
        d.eq_active[self.weld_ids] = 0
        z = self.cfg.belt_top + self.cfg.package_half[2] + 1e-4
        for k in range(self.MAX_PACKAGES):
            a = self.pkg_qpos[k]
            if k < len(ep.package_start):
                d.qpos[a : a + 3] = (*ep.package_start[k], z)
            else:  # unused packages rest under the table
                d.qpos[a : a + 3] = (-2.0 - 0.2 * k, 0.0, -0.72)
            d.qpos[a + 3 : a + 7] = (1, 0, 0, 0)
        self.n_packages = len(ep.package_start)
        self.frame, self.hand_command, self.held = 0, 0.0, -1  # held: the welded package's index, -1 for none
        self.events = {"grasps": [], "closings": []}  # (frame, package) of every weld; _closing of every closing
        self.events |= {"cue_frame": None, "start_frame": None}  # the red package actionable; the arm off home
        mujoco.mj_forward(m, d)
        return self.observe()

    # -- stepping ------------------------------------------------------------------------
    def step(self, action) -> dict:
        """Apply one 10 Hz action: 7 joint targets (rad, clipped to the joint limits) and a hand
        command (> 0.5 closes). Returns the next observation."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_WIDTH,):
            raise SimulationError(f"action must be {ACTION_WIDTH} numbers (joint targets, hand), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise SimulationError(f"action has non-finite values at frame {self.frame}: {action.tolist()}")
        if self.episode is None:
            raise SimulationError("call reset(seed) before step()")
        m, d = self.model, self.data
        d.ctrl[:7] = np.clip(action[:7], JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        if action[7] > 0.5 and self.hand_command <= 0.5:  # the hand starts to close
            self.events["closings"].append(self._closing())
        self.hand_command = float(action[7] > 0.5)
        for _ in range(self.cfg.substeps):
            self._update_grasp()
            self._drive_belt()
            mujoco.mj_step(m, d)
        self.frame += 1
        ev = self.events
        if ev["cue_frame"] is None and self.package_pos(0)[1] >= self.cfg.actionable_y:
            ev["cue_frame"] = self.frame  # the operator's cue to start (Teleoperator's WAIT ends after it)
        if ev["start_frame"] is None and not self.arm_home():
            ev["start_frame"] = self.frame
        return self.observe()

    def red_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """The red package's centre from the TCP in the hand frame (3,), as the grasp rule reads it, and per
        world axis x, y, z (across the belt, along it, height) its size over the grasp tolerance (3,)."""
        p_tcp, R = self.tcp()
        rel = R.T @ (self.package_pos(0) - p_tcp)  # (3,) in the hand frame
        axes = [int(np.argmax(np.abs(R[i]))) for i in range(3)]  # hand axis nearest world x, y, z
        return rel, np.array([abs(rel[a]) / GRASP_TOL[a] for a in axes])

    def _closing(self) -> dict:
        """Where the red package is as the hand starts to close (failure diagnosis): its offset from the TCP
        in world x, y, z and in the hand frame, and per axis (across, along, height) over the grasp tolerance."""
        rel, over = self.red_offset()
        mm = lambda v: [round(float(x), 4) for x in v]  # metres to 0.1 mm
        out = {"frame": self.frame, "offset_m": mm(self.package_pos(0) - self.tcp()[0]), "hand_offset_m": mm(rel)}
        return out | {"over_tolerance": [round(float(x), 2) for x in over]}

    def _drive_belt(self):
        """The belt: every unheld package resting on it moves with the belt speed."""
        cfg, d, n = self.cfg, self.data, self.n_packages
        top = cfg.belt_top + cfg.package_half[2]
        x, y, z = d.qpos[self.pkg_qpos[:n, None] + np.arange(3)].T  # (n,) each
        on = (np.abs(x - cfg.belt_x) < cfg.belt_half_width) & (-2.3 < y) & (y < 1.3) & (z < top + 0.01)  # on the belt
        if 0 <= self.held < n:
            on[self.held] = False
        v = self.pkg_dof[:n][on]  # each package's free joint: 3 linear, 3 angular velocities
        d.qvel[v], d.qvel[v + 1] = 0.0, self.episode.belt_speed
        d.qvel[(v[:, None] + np.arange(3, 6)).ravel()] = 0.0

    def _package_in_hand(self) -> int:
        """Index of the package whose centre lies between the fingers, or -1."""
        d = self.data
        p_tcp = d.site_xpos[self.tcp_site]
        R = d.site_xmat[self.tcp_site].reshape(3, 3)
        best, best_dist = -1, np.inf
        for k in range(self.n_packages):
            rel = R.T @ (d.xpos[self.pkg_body[k]] - p_tcp)  # package centre in the hand frame
            if np.all(np.abs(rel) < GRASP_TOL) and np.linalg.norm(rel) < best_dist:
                best, best_dist = k, np.linalg.norm(rel)
        return best

    def _update_grasp(self):
        """Hand command -> finger target and weld. Closing with a package between the fingers
        welds it to the hand (fingers stop at its faces); opening releases it."""
        d = self.data
        half_width = self.cfg.package_half[0]  # the fingers close along world x
        if self.hand_command > 0.5:
            if self.held < 0 and d.qpos[self.finger_qpos] < half_width + 0.004:
                k = self._package_in_hand()
                if k >= 0:
                    self._weld(k)
            d.ctrl[self.hand_actuator] = half_width if self.held >= 0 else 0.0
        else:
            if self.held >= 0:
                d.eq_active[self.weld_ids[self.held]] = 0
                self.held = -1
            d.ctrl[self.hand_actuator] = FINGER_OPEN

    def _weld(self, k: int):
        """Switch on the hand-package weld at the current relative pose."""
        m, d = self.model, self.data
        R1 = d.xmat[self.hand_body].reshape(3, 3)
        rel_pos = R1.T @ (d.xpos[self.pkg_body[k]] - d.xpos[self.hand_body])
        q1_inv = np.zeros(4)
        mujoco.mju_negQuat(q1_inv, d.xquat[self.hand_body])
        rel_quat = np.zeros(4)
        mujoco.mju_mulQuat(rel_quat, q1_inv, d.xquat[self.pkg_body[k]])
        eq = self.weld_ids[k]
        m.eq_data[eq, :11] = np.r_[0.0, 0.0, 0.0, rel_pos, rel_quat, 1.0]  # anchor, relative pose, torque scale
        d.eq_active[eq] = 1
        self.held = k
        self.events["grasps"].append((self.frame, k))

    # -- observations --------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """(8,) float32: 7 joint positions and the hand closure in [0, 1]."""
        d = self.data
        closure = 1.0 - d.qpos[self.finger_qpos] / FINGER_OPEN
        return np.concatenate([d.qpos[self.arm_qpos], [closure]]).astype(np.float32)

    def render(self, camera: str) -> np.ndarray:
        if self.renderer is None:
            raise SimulationError("this world was built with render=False")
        self.renderer.update_scene(self.data, camera=camera)
        return self.renderer.render().copy()

    def observe(self) -> dict:
        obs = {"state": self.state(), "instruction": self.cfg.instruction}
        if self.renderer is not None:
            obs["head"], obs["wrist"] = self.render("head"), self.render("wrist")
        return obs

    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation (3, 3) of the point between the fingertips."""
        return self.data.site_xpos[self.tcp_site].copy(), self.data.site_xmat[self.tcp_site].reshape(3, 3).copy()

    def package_pos(self, k: int) -> np.ndarray:
        return self.data.xpos[self.pkg_body[k]].copy()

    def in_basket(self, k: int) -> bool:
        """Package k rests inside the basket walls and is not held."""
        x, y, z = self.package_pos(k)
        (bx, by), b = self.cfg.basket_pos, self.cfg.basket_half
        return k != self.held and abs(x - bx) < b and abs(y - by) < b and z < 0.1

    def on_table_spot(self, k: int) -> bool:
        """Package k rests on the table at TABLE_SPOT (within TABLE_TOL) and is not held."""
        x, y, z = self.package_pos(k)
        return k != self.held and np.hypot(x - TABLE_SPOT[0], y - TABLE_SPOT[1]) < TABLE_TOL and z < 0.05

    def arm_home(self) -> bool:
        """The gripper is back at the home pose (within HOME_TOL)."""
        return bool(np.linalg.norm(self.tcp()[0] - HOME_TCP) < HOME_TOL)

    def red_lost(self) -> bool:
        """The red package is out of every controller's reach: off the belt's end or on the floor, unheld."""
        x, y, z = self.package_pos(0)
        return self.held != 0 and (y > 1.05 or z < 0.0)

    def task_done(self) -> bool:
        """The task's one success rule: the red package rests in the basket and the arm is home."""
        return bool(self.in_basket(0) and self.arm_home())

    def failure(self) -> str:
        """Why the episode has not succeeded (so far): the first that applies of FAILURES."""
        if self.task_done():
            return "success"
        if self.in_basket(0):
            return "in basket, arm not home"
        if self.held == 0:
            return "still holding it"
        if 0 in self._grasped():
            return "dropped"
        if self._grasped() - {0}:
            return "wrong package"
        if not self.events["closings"]:
            return "never closed the hand"
        first = self.events["closings"][0]  # the first closing missed it: on which axis was it furthest out?
        dy = first["offset_m"][1]
        worst = int(np.argmax(first["over_tolerance"]))  # 0 across the belt, 1 along it, 2 height
        if worst == 1:  # the belt moves +y: a package still short of the hand means it closed early
            return "missed: closed too early" if dy < 0 else "missed: closed too late"
        return "missed: off across the belt" if worst == 0 else "missed: off in height"

    def _grasped(self) -> set:
        """The packages grasped so far."""
        return {k for _, k in self.events["grasps"]}

    def outcome(self) -> dict:
        """Task metrics of the episode so far. start_delay_s: seconds from the red package becoming
        actionable to the arm first leaving home (negative: it left before); None before the cue or
        while still home."""
        ev, fps = self.events, self.cfg.control_hz
        drops = sum(1 for k in self._grasped() if k != self.held and not self.in_basket(k))
        wrong_picks = sum(k != 0 for _, k in ev["grasps"])
        g = next((t for t, k in ev["grasps"] if k == 0), None)  # the first grasp of the red package
        cue, start = ev["cue_frame"], ev["start_frame"]
        out = {"success": self.task_done(), "failure": self.failure(), "closings": list(ev["closings"])}
        out |= {"wrong_picks": int(wrong_picks), "drops": int(drops), "frames": int(self.frame)}
        out |= {"cycle_time_s": self.frame / fps, "time_to_first_grasp_s": None if g is None else g / fps}
        delay = None if cue is None or start is None else (start - cue) / fps
        return out | {"cue_frame": cue, "start_frame": start, "start_delay_s": delay}

    # -- 2D boxes in the head image ------------------------------------------------------
    def boxes(self, camera: str = "head") -> list[dict]:
        """Per-object 2D boxes in `camera`'s image, as an annotation export lists them:
        ``{"label", "id", "bbox": [x1, y1, x2, y2] (pixels, clipped), "visible"}``. Boxes are the
        projection of each object's geometry; `visible` is False when nothing of it falls in
        the image (its bbox is then null)."""
        objects = [(name, name) for name in ("basket", "arm", "gripper")]  # (label, id)
        objects += [("target_package" if k == 0 else "package", f"package{k}") for k in range(self.n_packages)]
        return [self._project_box(label, oid, self._annotation_geoms[oid], camera) for label, oid in objects]

    def _project_box(self, label, oid, geoms, camera) -> dict:
        m, d, S = self.model, self.data, self.cfg.image_size
        cam = m.camera(camera).id
        c = d.cam_xpos[cam]
        R = d.cam_xmat[cam].reshape(3, 3)  # columns: camera x, y, z in world
        f = 0.5 * S / np.tan(0.5 * np.deg2rad(m.cam_fovy[cam]))
        corners = np.concatenate([_geom_corners(m, d, g) for g in geoms])  # (8G, 3)
        pc = (corners - c) @ R  # (8G, 3) in the camera frame
        depth = -pc[:, 2]
        front = depth > 1e-3
        result = {"label": label, "id": oid, "bbox": None, "visible": False}
        if not front.any():
            return result
        u = 0.5 * S + f * pc[front, 0] / depth[front]
        v = 0.5 * S - f * pc[front, 1] / depth[front]
        x1, x2 = np.clip([u.min(), u.max()], 0, S)
        y1, y2 = np.clip([v.min(), v.max()], 0, S)
        if x2 - x1 > 0 and y2 - y1 > 0:
            result.update(bbox=[round(float(x), 2) for x in (x1, y1, x2, y2)], visible=True)
        return result


def _geom_corners(m, d, g) -> np.ndarray:
    """(8, 3) world corners of the local bounding box of geom g."""
    size = m.geom_size[g]
    t = m.geom_type[g]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        ext = size
    elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        ext = np.array([size[0], size[0], size[1] + size[0]])
    elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        ext = np.array([size[0], size[0], size[1]])
    else:
        ext = np.full(3, size[0])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return d.geom_xpos[g] + (signs * ext) @ d.geom_xmat[g].reshape(3, 3).T


def _make_renderer(model, size: int):
    try:
        return mujoco.Renderer(model, height=size, width=size)
    except Exception as err:  # no usable OpenGL context
        raise SimulationError(
            f"MuJoCo cannot render offscreen (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {err}\n"
            "Install EGL (`apt-get install libegl1 libgl1-mesa-dri`, the default here) or OSMesa (`apt-get install "
            "libosmesa6`, with MUJOCO_GL=osmesa set before anything imports mujoco)."
        ) from err


# ---- Inverse kinematics and the scripted teleoperator ---------------------------------------------

# The hand points down with the fingers closing across the belt (world x).
GRASP_ROT = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
HOME_TCP = np.array([0.32, 0.0, 0.42])
HOME_TOL = 0.06  # m: the arm is home when the gripper is this close to HOME_TCP
GRASP_TOL = np.array([0.025, 0.03, 0.03])  # m: a closing hand welds a package whose centre is this close (hand frame)
FAILURES = (  # ConveyorWorld.failure's answers in the order it tries them; "policy error": the policy raised
    *("success", "in basket, arm not home", "still holding it", "dropped", "wrong package", "never closed the hand"),
    *("missed: off across the belt", "missed: closed too early", "missed: closed too late", "missed: off in height"),
    "policy error",
)
GOALS = ("basket", "table", "hover", "home")  # what an episode's operator does: the task's, then the mixture's
TABLE_SPOT = np.array([0.26, 0.22])  # x, y on the table where "put it on the table" places the package (m)
TABLE_TOL = 0.08  # m: a package this close to TABLE_SPOT, resting on the table, has been put there
READY_Q = np.array([0.0, -0.6, 0.0, -2.3, 0.0, 1.7, 0.785 - np.pi / 2])


class IK:
    """Damped least squares on MuJoCo's site Jacobian, with a null-space pull toward a rest
    posture. Runs on its own MjData so it never touches the simulation."""

    def __init__(self, model, damping: float = 0.05):
        self.m, self.d = model, mujoco.MjData(model)
        self.site = model.site("tcp").id
        self.qadr = np.array([model.jnt_qposadr[model.joint(f"joint{i + 1}").id] for i in range(7)])
        self.dadr = np.array([model.jnt_dofadr[model.joint(f"joint{i + 1}").id] for i in range(7)])
        self.damping = damping

    def solve(self, q0, p_des, R_des, rest=None, iters: int = 12) -> np.ndarray:
        m, d, q = self.m, self.d, np.array(q0, float)
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(iters):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            p = d.site_xpos[self.site]
            R = d.site_xmat[self.site].reshape(3, 3)
            e_pos = p_des - p
            c = np.cross(R.T, R_des.T)  # (3, 3): row i is column i of R crossed with column i of R_des
            e_rot = 0.5 * (c[0] + c[1] + c[2])
            err = np.concatenate([e_pos, e_rot])  # (6,)
            if np.linalg.norm(e_pos) < 1e-4 and np.linalg.norm(e_rot) < 1e-3:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, self.site)
            J = np.vstack([jacp[:, self.dadr], jacr[:, self.dadr]])  # (6, 7)
            JJt = J @ J.T + self.damping**2 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, err)  # (7,) damped least squares
            if rest is not None:  # null-space pull toward `rest`
                N = np.eye(7) - J.T @ np.linalg.solve(JJt, J)
                dq += N @ (0.1 * (rest - q))
            q = np.clip(q + dq, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        return q

    def fk(self, q) -> tuple[np.ndarray, np.ndarray]:
        self.d.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.m, self.d)
        return self.d.site_xpos[self.site].copy(), self.d.site_xmat[self.site].reshape(3, 3).copy()


def _home_q() -> np.ndarray:
    model = mujoco.MjModel.from_xml_string(build_mjcf(WorldConfig(), 1))
    return IK(model).solve(READY_Q, HOME_TCP, GRASP_ROT, rest=READY_Q, iters=200)


HOME_Q = _home_q()  # joint configuration of the home pose (TCP at HOME_TCP, pointing down)


@dataclass
class TeleopConfig:
    """How the scripted operator moves."""

    speed: float = 0.45  # max Cartesian TCP speed (m/s)
    gain: float = 0.35  # fraction of the remaining distance covered per frame
    hover: float = 0.10  # approach height above the package (m)
    lift_z: float = 0.30  # carry height of the TCP (m)
    jitter: float = 0.012  # std of the operator's hand tremor while waiting (rad)
    ramp_frames: int = 5  # the hand speeds up over this many frames when it starts moving
    release_frames: int = 8  # hold the open hand over the basket this long
    return_frames: int = 22  # joint-space return to home takes this many frames
    settle_frames: int = 3  # rest at home before the episode ends


class Teleoperator:
    """The scripted operator. It reads the simulator's true state (as a human sees the scene),
    commands joint targets through IK and logs its own phase per frame."""

    def __init__(self, world: ConveyorWorld, seed: int, cfg: TeleopConfig | None = None, goal: str = "basket"):
        if goal not in GOALS:
            raise ValueError(f"goal must be one of {GOALS}, got {goal!r}")
        self.w, self.cfg, self.goal = world, cfg or TeleopConfig(), goal
        self.rng = np.random.default_rng([seed, 7])
        self.ik = IK(world.model)
        # A human is not a metronome: per-episode pace and pause lengths.
        self.speed = self.cfg.speed * self.rng.uniform(0.85, 1.15)
        self.release_frames = self.cfg.release_frames + int(self.rng.integers(-1, 3))
        self.return_frames = self.cfg.return_frames + int(self.rng.integers(-3, 4))
        self.q_cmd, self.p_cmd, self.jitter = HOME_Q.copy(), HOME_TCP.copy(), np.zeros(7)  # joints, TCP, tremor
        self.phase, self.sub = "WAIT", "wait"
        self.counter, self.moving, self.done = 0, 0, False  # moving: frames since the hand started (speed ramp)
        # The pretraining tasks' own durations, from a generator of their own (basket: nothing drawn).
        goal_rng = np.random.default_rng([seed, 13])
        self.hover_frames = int(goal_rng.integers(6, 16)) if goal == "hover" else 0  # follow above the package
        self.hold_frames = int(goal_rng.integers(25, 46)) if goal == "home" else 0  # hold home this long
        # What the human operator varies per episode; the scripted one keeps TeleopConfig's values.
        self.hover, self.lift_z, self.carry_drop = self.cfg.hover, self.cfg.lift_z, 0.05  # heights (m)
        self.descend_speed, self.grasp_frames = 0.3, 2  # m/s; frames closed before lifting
        self.release_xy = np.zeros(2)  # release point relative to the basket centre (m)
        self.home_q, self.settle_frames = HOME_Q, self.cfg.settle_frames  # where and how long the return ends
        self.reaction, self.seen = 0, 0  # frames from the package becoming actionable to the first motion; so far

    def _move_toward(self, goal, speed=None) -> np.ndarray:
        """One frame of smooth Cartesian motion: a fraction of the remaining distance, capped."""
        step = self.cfg.gain * (goal - self.p_cmd)
        cap = (speed or self.speed) / self.w.cfg.control_hz
        cap *= min(1.0, (self.moving + 1) / self.cfg.ramp_frames)  # a human accelerates smoothly
        self.moving += 1
        n = np.linalg.norm(step)
        if n > cap:
            step *= cap / n
        self.p_cmd = self.p_cmd + step
        return self.p_cmd

    def _ik(self, p):
        self.q_cmd = self.ik.solve(self.q_cmd, p, GRASP_ROT, rest=HOME_Q)

    def act(self) -> tuple[np.ndarray, str]:
        """The next action (8,) and the phase the operator is in while sending it."""
        if self.sub == "wait":
            q = self._wait()
            if q is not None:
                return np.append(q, 0.0).astype(np.float32), "WAIT"
        hand = self._reach_and_carry()
        if self.sub == "return":
            # 4. RETURN_HOME: minimum-jerk joint interpolation back to the home pose.
            self.counter += 1
            s = min(self.counter / self.return_frames, 1.0)
            s = 10 * s**3 - 15 * s**4 + 6 * s**5
            self.q_cmd = self.q_start + s * (self.home_q - self.q_start)
            if self.counter >= self.return_frames + self.settle_frames:
                self.done = True
        return np.append(self.q_cmd, hand).astype(np.float32), self.phase

    def _wait(self) -> np.ndarray | None:
        """1. WAIT: hold home with tremor until the red package is actionable. Returns the joints held
        this frame, or None once the operator starts to move (ACT from this frame on)."""
        w = self.w
        self.jitter = 0.85 * self.jitter + self.rng.normal(0, self.cfg.jitter * np.sqrt(1 - 0.85**2), 7)
        q = HOME_Q + self.jitter
        if self.goal == "home":  # "stay at the home position": hold it, then the episode ends
            self.counter += 1
            self.done = self.counter >= self.hold_frames
            return q
        self.seen += w.package_pos(0)[1] >= w.cfg.actionable_y
        if self.seen <= self.reaction:
            return q
        self.phase, self.sub = "ACT", "approach"
        self.q_cmd = q.copy()
        self.p_cmd = self.ik.fk(q)[0]
        return None

    def _reach_and_carry(self) -> float:
        """2. ACT and 3. RELEASE, one frame of the sub-step `self.sub` (approach, hover, descend,
        grasp, lift, transport, release): moves the commanded joints on; returns the hand command."""
        w = self.w
        v = w.episode.belt_speed
        red = w.package_pos(0)
        hand = 0.0
        dt = 1.0 / w.cfg.control_hz
        follow = v * 2 * dt  # the descending hand aims this far downstream (m)
        if self.sub == "approach":
            # intercept above the moving package, leading it by the remaining travel time
            dist = np.linalg.norm(red[:2] - self.p_cmd[:2])
            lead = v * (0.3 + dist / self.speed)  # along the belt (m)
            self._ik(self._move_toward(red + [0, lead, self.hover]))
            aligned = red + [0, v * 0.3, self.hover]
            if np.linalg.norm(aligned - self.p_cmd) < 0.02:  # above the package: descend
                self.sub, self.counter = ("hover", 0) if self.goal == "hover" else ("descend", self.counter)
        elif self.sub == "hover":
            # "move the gripper above the package": follow it at the approach height, then go home
            self._ik(self._move_toward(red + [0, v * 0.3, self.hover]))
            self.counter += 1
            if self.counter >= self.hover_frames:
                self.phase, self.sub, self.counter = "RETURN_HOME", "return", 0
                self.q_start = self.q_cmd.copy()
        elif self.sub == "descend":
            self._ik(self._move_toward(red + [0, follow, 0], speed=self.descend_speed))
            tcp = w.tcp()[0]
            if abs(tcp[2] - red[2]) < 0.012 and np.linalg.norm(tcp[:2] - red[:2]) < 0.015:
                self.sub, self.counter = "grasp", 0
        elif self.sub == "grasp":
            hand = 1.0
            self._ik(self._move_toward(red + [0, follow, 0], speed=self.descend_speed))
            self.counter += 1
            if w.held == 0 and self.counter >= self.grasp_frames:
                self.sub = "lift"
            elif self.counter > 12:  # missed: open and approach again
                self.sub = "approach"
                hand = 0.0
        elif self.sub == "lift":
            hand = 1.0
            self._ik(self._move_toward(np.array([self.p_cmd[0], self.p_cmd[1], self.lift_z])))
            if self.p_cmd[2] > self.lift_z - 0.05:
                self.sub = "transport"
        elif self.sub == "transport":
            hand = 1.0
            if self.goal == "table":  # low over the table spot, then open
                goal = np.array([*TABLE_SPOT, 0.07])
            else:
                bx, by = np.asarray(w.cfg.basket_pos) + self.release_xy
                goal = np.array([bx, by, self.lift_z - self.carry_drop])
            self._ik(self._move_toward(goal))
            if np.linalg.norm(goal - w.tcp()[0]) < 0.02:
                self.phase, self.sub, self.counter = "RELEASE", "release", 0
                hand = 0.0  # the first RELEASE action opens the hand
        elif self.sub == "release":
            # 3. RELEASE: open over the basket and let the package drop.
            self.counter += 1
            if self.counter > self.release_frames:
                self.phase, self.sub, self.counter = "RETURN_HOME", "return", 0
                self.q_start = self.q_cmd.copy()
        return hand


@dataclass(frozen=True)
class OperatorStyle:
    """One kind of human operator: the ranges its episodes draw from (uniform, per episode)."""

    name: str
    pace: tuple  # speed multiplier of the episode (x TeleopConfig.speed)
    reaction: tuple  # frames from "the package is actionable" to the first motion
    pause_rate: float  # chance per frame of stopping mid-motion (approach, lift, carry, return)
    pause_frames: tuple  # how long such a stop lasts
    curve: tuple  # sideways bow of the hand's path, as a share of the distance still to go


STYLES = (  # a careful operator, a quick one, an unsure one; each episode is one of the three
    OperatorStyle("steady", pace=(0.8, 1.0), reaction=(1, 5), pause_rate=0.01, pause_frames=(2, 5), curve=(0.0, 0.15)),
    OperatorStyle("brisk", pace=(1.0, 1.3), reaction=(0, 3), pause_rate=0.005, pause_frames=(1, 3), curve=(0.1, 0.3)),
    OperatorStyle(
        "hesitant", pace=(0.6, 0.85), reaction=(3, 12), pause_rate=0.04, pause_frames=(3, 10), curve=(0.0, 0.25)
    ),
)
OPERATORS = ("human", "scripted")  # the demonstrations' operator: HumanTeleoperator (default), Teleoperator
PAUSABLE = ("approach", "lift", "transport", "return")  # where a human stops mid-motion; never at the grasp


class HumanTeleoperator(Teleoperator):
    """An operator model of human teleoperation: one of STYLES per episode, and per episode its own
    pace, approach height, grasp and lift timing, carrying height, release point, return time and
    home pose (within HOME_TOL); within the episode the pace drifts (hesitations), the hand stops
    at random points mid-motion and paths bow sideways. It reads the same true state and keeps the
    same phase log as Teleoperator, and draws all of this from a generator of its own, [seed, 17]."""

    def __init__(self, world: ConveyorWorld, seed: int, cfg: TeleopConfig | None = None, goal: str = "basket"):
        super().__init__(world, seed, cfg, goal)
        rng = self.hrng = np.random.default_rng([seed, 17])
        self.style = STYLES[int(rng.integers(len(STYLES)))]
        st, c = self.style, self.cfg
        self.speed = c.speed * rng.uniform(*st.pace)
        self.reaction = int(rng.integers(st.reaction[0], st.reaction[1] + 1))
        self.hover = rng.uniform(0.07, 0.13)  # approach height above the package
        self.descend_speed = rng.uniform(0.22, 0.34)
        self.grasp_frames = int(rng.integers(2, 6))  # a firm squeeze before lifting: 2-5 frames
        self.lift_z = rng.uniform(0.27, 0.36)  # carrying height (the basket rim is far below)
        self.carry_drop = rng.uniform(0.02, 0.08)  # how far the hand sinks over the basket before opening
        self.release_xy = rng.uniform(-0.035, 0.035, 2)  # anywhere well inside the basket
        self.release_frames, self.return_frames = int(rng.integers(6, 15)), int(rng.integers(16, 33))
        self.settle_frames = int(rng.integers(3, 10))
        off = rng.normal(size=3)
        off *= rng.uniform(0.0, 0.03) / np.linalg.norm(off)  # home held within 3 cm (HOME_TOL 6 cm)
        self.home_q = self.ik.solve(HOME_Q, HOME_TCP + off, GRASP_ROT, rest=HOME_Q, iters=50)
        self.bow = rng.uniform(*st.curve) * rng.choice([-1.0, 1.0])
        self.drift, self.pause, self.last = 1.0, 0, None

    def _move_toward(self, goal, speed=None) -> np.ndarray:
        d = goal - self.p_cmd
        side = np.array([-d[1], d[0], 0.0])  # horizontal, perpendicular to the way still to go
        bent = goal + self.bow * side if speed is None else goal  # slow, precise moves go straight
        return super()._move_toward(bent, speed)

    def act(self) -> tuple[np.ndarray, str]:
        rng, st = self.hrng, self.style
        if self.pause > 0:  # stopped: the same command again
            self.pause -= 1
            return self.last, self.phase
        # the pace drifts slowly around the episode's own (hesitation and hurry), 0.7-1.3 x
        self.drift = float(np.clip(self.drift + 0.1 * (1.0 - self.drift) + rng.normal(0, 0.05), 0.7, 1.3))
        base = self.speed
        self.speed = base * self.drift
        started = self.moving > 6 and (self.sub != "return" or self.counter > 4)
        if self.sub in PAUSABLE and started and rng.random() < st.pause_rate and self.last is not None:
            self.pause = int(rng.integers(st.pause_frames[0], st.pause_frames[1] + 1)) - 1
            self.moving = 0  # after a stop the hand accelerates again
            self.speed = base
            return self.last, self.phase
        action, phase = super().act()
        self.speed, self.last = base, action
        return action, phase


def make_operator(world: ConveyorWorld, seed: int, goal: str = "basket", operator: str = "human") -> Teleoperator:
    """The demonstrations' operator of OPERATORS."""
    if operator not in OPERATORS:
        raise ValueError(f"operator must be one of {OPERATORS}, got {operator!r}")
    return (HumanTeleoperator if operator == "human" else Teleoperator)(world, seed, goal=goal)


# ---- A teleoperated episode -----------------------------------------------------------------------


def run_expert_episode(
    world: ConveyorWorld, seed: int, record: bool = False, frames=None, goal: str = "basket", operator: str = "human"
) -> dict:
    """One teleoperated episode toward `goal` (GOALS; the evaluated task: "basket"). With
    `record`, returns the per-frame observations, actions, teleoperator phases and head-camera
    boxes as well, and per frame whether a red package rests in the basket."""
    obs = world.reset(seed)
    op = make_operator(world, seed, goal, operator)
    reds = [k for k in range(world.n_packages) if world.cfg.colors[k] == "red"]
    rec = {k: [] for k in ("state", "action", "head", "wrist", "phase", "boxes", "red_in_basket")}
    while not op.done and world.frame < world.cfg.max_frames:
        action, phase = op.act()
        if record:
            red_in_basket = any(world.in_basket(k) for k in reds)
            row = (obs["state"], action, obs["head"], obs["wrist"], PHASES.index(phase), world.boxes(), red_in_basket)
            for column, value in zip(rec.values(), row):
                column.append(value)
        if frames is not None:
            frames.append((obs["head"], obs["wrist"], phase))
        obs = world.step(action)
    out = world.outcome()
    out |= {"success": goal_done(world, goal), "seed": seed, "belt_speed": world.episode.belt_speed}
    if isinstance(op, HumanTeleoperator):
        out["style"] = op.style.name
    if record:
        out["record"] = {k: (np.stack(v) if k != "boxes" else v) for k, v in rec.items()}
    return out


def goal_done(world: ConveyorWorld, goal: str) -> bool:
    """Whether the operator's episode reached `goal`: "basket" is the task's own rule
    (ConveyorWorld.task_done); "table" puts package 0 at TABLE_SPOT; "hover" and "home" end at
    home without ever grasping. Every goal ends with the arm home."""
    if goal == "basket":
        return world.task_done()
    if goal == "table":
        return bool(world.on_table_spot(0) and world.arm_home())
    return bool(world.arm_home() and not world.events["grasps"])


# ---- The pretraining mixture: instruction-conditioned tasks in this world that are not the task ----


@dataclass(frozen=True)
class Task:
    """One instruction-conditioned task in the conveyor world: the operator takes package 0 (of
    colour `target`) to `goal` on a belt at `belt_speed`, among `n_distractors` other packages."""

    name: str
    target: str  # colour of package 0, the one the instruction names
    goal: str  # GOALS: "basket", "table", "hover" (follow above it, no grasp), "home" (hold home)
    belt_speed: tuple = (0.05, 0.09)  # m/s; (0, 0) is a stopped belt
    n_distractors: tuple = (1, 4)
    basket_pos: tuple = (0.15, 0.50)
    others: tuple = ("red", "white", "green", "yellow")  # colours of packages 1.. (the target's own left out)
    share: float = 1.0  # relative number of episodes in the mixture

    @property
    def instruction(self) -> str:
        belt = "the stopped conveyor" if self.belt_speed[1] == 0 else "the conveyor"
        if self.goal == "home":
            return "stay at the home position"
        if self.goal == "hover":
            return f"move the gripper above the {self.target} package"
        place = "in the blue basket" if self.goal == "basket" else "on the table"
        return f"pick up the {self.target} package from {belt} and put it {place}"

    def world_config(self, image_size: int = WorldConfig.image_size) -> WorldConfig:
        """The world of this task: the task's scene with this task's colours, belt and basket."""
        others = [c for c in self.others if c != self.target]
        colors = (self.target, *others, "white", "white", "white")[: ConveyorWorld.MAX_PACKAGES]
        task = dict(belt_speed=self.belt_speed, n_distractors=self.n_distractors, basket_pos=self.basket_pos)
        return WorldConfig(image_size=image_size, colors=colors, instruction=self.instruction, **task)


# The evaluated task: the red package from the moving belt into the basket, after waiting for it.
TASK = Task("red_to_basket", "red", "basket", others=("white",) * 4)
assert TASK.world_config() == WorldConfig() and TASK.instruction == INSTRUCTION


def performs_the_task(task: Task) -> bool:
    """Whether `task` is the evaluated one: the red package into the basket (from any belt)."""
    return task.target == "red" and task.goal == "basket"


# The mixture the base policy (the pi0.5 stand-in) is pretrained on. Same scene, cameras, arm and
# objects; other colours, places, belt speeds and basket positions; never the red package into the
# basket (performs_the_task is False for every entry: checked here, and tested in the world).
# White, the task's distractor colour, is in the scenes but never the target: a base taught to pick
# a colour starts for a package of it at the line, whatever colour the instruction names.
MIXTURE = (
    Task("green_to_basket", "green", "basket", belt_speed=(0.04, 0.10)),
    Task("yellow_to_shifted_basket", "yellow", "basket", belt_speed=(0.04, 0.10), basket_pos=(0.08, 0.56)),
    Task("red_to_table", "red", "table", belt_speed=(0.04, 0.10)),
    Task("green_to_table", "green", "table", belt_speed=(0.04, 0.10)),
    Task("yellow_from_stopped_belt_to_basket", "yellow", "basket", belt_speed=(0.0, 0.0), n_distractors=(0, 3)),
    Task("red_from_stopped_belt_to_table", "red", "table", belt_speed=(0.0, 0.0), n_distractors=(0, 3)),
    Task("hover_red", "red", "hover", belt_speed=(0.04, 0.10), share=0.5),
    Task("hover_green", "green", "hover", belt_speed=(0.04, 0.10), share=0.5),
    Task("hold_home", "red", "home", share=0.5),
)
assert not any(performs_the_task(t) for t in MIXTURE) and INSTRUCTION not in {t.instruction for t in MIXTURE}
