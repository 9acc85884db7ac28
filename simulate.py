"""The MuJoCo conveyor world and the scripted teleoperator (paper Sec. 3.1).

The paper's demonstrations come from a teleoperated real robot: red packages (targets) and
white packages (distractors) ride a conveyor past a 7-DoF arm, which waits, grasps a red
package, puts it into a blue basket and returns home (WAIT -> ACT -> RELEASE -> RETURN_HOME).
This file builds that world in code and a scripted teleoperator that solves it:

  * ``WorldConfig`` / ``build_mjcf``  the scene as an MJCF string (primitive geoms only)
  * ``ConveyorWorld``                 reset(seed) / step(action) at 10 Hz, two cameras,
                                      per-frame 2D object boxes, task events
  * ``Teleoperator``                  inverse kinematics (damped least squares on MuJoCo's
                                      Jacobians), one WAIT -> ACT -> RELEASE -> RETURN_HOME
                                      cycle per episode; logs its own phase (for validating
                                      the label construction in data.py only)
  * ``run_episode`` / ``main``        the command line

Usage:
    python simulate.py --policy expert --episodes 10 --seed 0 [--video runs/expert.mp4]

Conventions: action = 7 joint targets (rad) + hand command (0 open, 1 close);
state = 7 joint positions (rad) + hand closure (0 open .. 1 fully closed).
The package is carried by an explicit weld that the hand command toggles when the package is
between the fingers (never teleported); the belt carries unheld packages at its speed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering without a display

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

PHASES = ("WAIT", "ACT", "RELEASE", "RETURN_HOME")
INSTRUCTION = "pick up the red package from the conveyor and put it in the blue basket"

# Franka-Panda-like kinematics: modified DH parameters (a_{i-1}, d_i, alpha_{i-1}) and joint
# limits from the public Panda specification. The flange sits d = 0.107 past joint 7.
PANDA_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
)
PANDA_FLANGE = 0.107
JOINT_LIMITS = np.array([
    (-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698),
    (-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973),
])
FINGER_OPEN = 0.04   # finger travel per side (m) when open


class SimulationError(RuntimeError):
    """A world that cannot be built or rendered, or an action that cannot be applied."""


@dataclass
class WorldConfig:
    """Everything that defines the conveyor world. Two runs with equal configs and seeds are
    bit-identical."""

    image_size: int = 64                 # head and wrist images are image_size x image_size RGB
    control_hz: float = 10.0             # policy / teleoperator rate (the paper's data: 10 Hz)
    physics_dt: float = 0.005            # MuJoCo timestep; control_hz * physics_dt * substeps = 1
    belt_speed: tuple = (0.05, 0.09)     # per-episode belt speed range (m/s)
    belt_x: float = 0.55                 # belt centre line, distance in front of the robot (m)
    belt_half_width: float = 0.10
    belt_top: float = 0.06               # belt surface height above the table (m)
    package_half: tuple = (0.03, 0.03, 0.025)  # package half extents (m)
    lateral_jitter: float = 0.04         # packages ride at belt_x +- this (m)
    n_distractors: tuple = (1, 4)        # white packages per episode, inclusive range
    red_wait: tuple = (2.5, 5.5)         # seconds until the red package becomes actionable
    actionable_y: float = -0.30          # the red package is actionable past this belt position
    basket_pos: tuple = (0.15, 0.50)     # basket centre on the table (m)
    basket_half: float = 0.10            # inner half width of the basket (m)
    max_frames: int = 250                # an episode is cut after this many control frames

    @property
    def substeps(self) -> int:
        return int(round(1.0 / (self.control_hz * self.physics_dt)))


# ----------------------------------------------------------------------------------------------
# The scene, written as MJCF
# ----------------------------------------------------------------------------------------------

def _xyaxes(forward, up) -> str:
    """MJCF camera orientation looking along `forward` (cameras look down their -z axis)."""
    f = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return " ".join(f"{v:.5f}" for v in (*x, *y))


def _vec(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _arm_mjcf() -> str:
    """The 7-DoF arm: one body per DH frame, capsule links between joint origins, joint
    housings as cylinders, and a two-finger hand at the flange."""
    bodies, closing = [], []
    for i, (a, d, alpha) in enumerate(PANDA_DH):
        # Modified DH: T_i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i).
        pos = (a, -np.sin(alpha) * d, np.cos(alpha) * d)
        quat = (np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0)
        if i + 1 < len(PANDA_DH):
            a2, d2, al2 = PANDA_DH[i + 1]
            nxt = (a2, -np.sin(al2) * d2, np.cos(al2) * d2)
        else:
            nxt = (0.0, 0.0, PANDA_FLANGE)
        lo, hi = JOINT_LIMITS[i]
        color = "0.92 0.92 0.92 1" if i % 2 == 0 else "0.8 0.8 0.82 1"
        link = ""
        if np.linalg.norm(nxt) > 1e-6:
            link = f'<geom class="link" type="capsule" size="0.045" fromto="0 0 0 {_vec(nxt)}" rgba="{color}"/>'
        if i == 0:  # the column from the base up to joint 2
            link += '<geom class="link" type="capsule" size="0.05" fromto="0 0 -0.2 0 0 0" rgba="0.92 0.92 0.92 1"/>'
        bodies.append(
            f'<body name="link{i + 1}" pos="{_vec(pos)}" quat="{_vec(quat)}" gravcomp="1">'
            f'<joint name="joint{i + 1}" axis="0 0 1" range="{lo} {hi}" armature="0.1" damping="1"/>'
            f'<geom class="link" type="cylinder" size="0.05 0.055" rgba="0.25 0.25 0.28 1"/>{link}'
        )
        closing.append("</body>")
    hand = f"""
      <body name="hand" pos="0 0 {PANDA_FLANGE}" quat="{_vec((np.cos(-np.pi / 8), 0, 0, np.sin(-np.pi / 8)))}" gravcomp="1">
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
    return "".join(bodies) + hand + "".join(closing)


def build_mjcf(cfg: WorldConfig, n_packages: int) -> str:
    """The whole scene. Packages are free bodies; package 0 is red, the rest white. Each package
    has an (inactive) weld to the hand that the world switches on when it is grasped."""
    hx, hy, hz = cfg.package_half
    bx, by = cfg.basket_pos
    b = cfg.basket_half
    wall = 0.008
    packages, welds = [], []
    for k in range(n_packages):
        rgba = "0.85 0.08 0.08 1" if k == 0 else "0.93 0.93 0.93 1"
        # Parked below the table until reset() places them on the belt.
        packages.append(
            f'<body name="package{k}" pos="{-2.0 - 0.2 * k} 0 -0.5"><freejoint name="package{k}"/>'
            f'<geom name="package{k}" type="box" size="{hx} {hy} {hz}" rgba="{rgba}" mass="0.08" '
            f'friction="1.0 0.01 0.001"/></body>'
        )
        welds.append(f'<weld name="grasp{k}" body1="hand" body2="package{k}" active="false"/>')
    belt_len = 1.8
    belt_cy = -0.5
    walls = "".join(
        f'<geom class="basket" type="box" size="{sx} {sy} 0.05" pos="{px} {py} 0.05"/>'
        for sx, sy, px, py in (
            (wall, b + wall, bx - b - wall, by), (wall, b + wall, bx + b + wall, by),
            (b, wall, bx, by - b - wall), (b, wall, bx, by + b + wall))
    )
    size = max(cfg.image_size, 64)
    return f"""
<mujoco model="conveyor">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.physics_dt}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="4" numquads="1"/>
    <global offwidth="{max(size, 640)}" offheight="{max(size, 480)}"/>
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
    {''.join(packages)}
  </worldbody>
  <equality>
    <joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0"/>
    {''.join(welds)}
  </equality>
  <actuator>
    {''.join(f'<position name="act{i + 1}" joint="joint{i + 1}" ctrlrange="{lo} {hi}"/>' for i, (lo, hi) in enumerate(JOINT_LIMITS))}
    <position name="hand" joint="finger_left" ctrlrange="0 {FINGER_OPEN}" kp="300" kv="20"/>
  </actuator>
</mujoco>"""


# ----------------------------------------------------------------------------------------------
# The world
# ----------------------------------------------------------------------------------------------

@dataclass
class Episode:
    """The random draw that makes one episode (all from `seed`)."""

    seed: int
    belt_speed: float
    package_start: np.ndarray   # (K, 2) x, y of each package at t = 0; row 0 is the red one


class ConveyorWorld:
    """The conveyor task at `control_hz`. Observations are dicts with ``head`` and ``wrist``
    (S, S, 3) uint8 images, ``state`` (8,) float32 and ``instruction``."""

    MAX_PACKAGES = 5

    def __init__(self, cfg: WorldConfig | None = None, render: bool = True):
        self.cfg = cfg or WorldConfig()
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
        self.renderer = None
        if render:
            self.renderer = _make_renderer(m, self.cfg.image_size)
        self.episode: Episode | None = None

    # -- geometry groups for the box annotations -------------------------------------------
    def _group_geoms(self) -> dict:
        m = self.model
        arm_bodies = {m.body(n).id for n in ["hand", "finger_left", "finger_right"] + [f"link{i + 1}" for i in range(7)]}
        hand_bodies = {m.body(n).id for n in ("hand", "finger_left", "finger_right")}
        groups = {"basket": [], "arm": [], "gripper": []}
        for g in range(m.ngeom):
            body = m.geom_bodyid[g]
            if body == m.body("basket").id:
                groups["basket"].append(g)
            if body in arm_bodies:
                groups["arm"].append(g)
            if body in hand_bodies:
                groups["gripper"].append(g)
        for k in range(self.MAX_PACKAGES):
            groups[f"package{k}"] = [m.geom(f"package{k}").id]
        return groups

    # -- episode sampling ----------------------------------------------------------------
    def sample_episode(self, seed: int) -> Episode:
        """Belt speed, red package timing and distractors, drawn from `seed` alone."""
        cfg, rng = self.cfg, np.random.default_rng(seed)
        v = rng.uniform(*cfg.belt_speed)
        # The red package reaches the actionable line after `red_wait` seconds.
        y_red = cfg.actionable_y - v * rng.uniform(*cfg.red_wait)
        ys = [y_red]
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
        d.qpos[self.finger_qpos: self.finger_qpos + 2] = FINGER_OPEN
        d.ctrl[self.hand_actuator] = FINGER_OPEN
        d.eq_active[self.weld_ids] = 0
        z = self.cfg.belt_top + self.cfg.package_half[2] + 1e-4
        for k in range(self.MAX_PACKAGES):
            a = self.pkg_qpos[k]
            if k < len(ep.package_start):
                d.qpos[a: a + 3] = (*ep.package_start[k], z)
            else:  # unused packages rest under the table
                d.qpos[a: a + 3] = (-2.0 - 0.2 * k, 0.0, -0.72)
            d.qpos[a + 3: a + 7] = (1, 0, 0, 0)
        self.n_packages = len(ep.package_start)
        self.frame = 0
        self.hand_command = 0.0
        self.held = -1                       # index of the welded package, -1 for none
        self.events = {"grasps": [], "wrong_picks": 0, "drops": 0, "first_grasp_frame": None}
        self._ever_held: set = set()
        mujoco.mj_forward(m, d)
        return self.observe()

    # -- stepping ------------------------------------------------------------------------
    def step(self, action) -> dict:
        """Apply one 10 Hz action: 7 joint targets (rad, clipped to the joint limits) and a hand
        command (> 0.5 closes). Returns the next observation."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (8,):
            raise SimulationError(f"action must have shape (8,) = 7 joint targets + hand command, got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise SimulationError(f"action has non-finite values at frame {self.frame}: {action.tolist()}")
        if self.episode is None:
            raise SimulationError("call reset(seed) before step()")
        m, d = self.model, self.data
        d.ctrl[:7] = np.clip(action[:7], JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        self.hand_command = float(action[7] > 0.5)
        for _ in range(self.cfg.substeps):
            self._update_grasp()
            self._drive_belt()
            mujoco.mj_step(m, d)
        self.frame += 1
        return self.observe()

    def _drive_belt(self):
        """The belt: every unheld package resting on it moves with the belt speed."""
        cfg, d = self.cfg, self.data
        top = cfg.belt_top + cfg.package_half[2]
        for k in range(self.n_packages):
            if k == self.held:
                continue
            x, y, z = d.qpos[self.pkg_qpos[k]: self.pkg_qpos[k] + 3]
            on_belt = abs(x - cfg.belt_x) < cfg.belt_half_width and -2.3 < y < 1.3 and z < top + 0.01
            if on_belt:
                v = self.pkg_dof[k]
                d.qvel[v: v + 2] = (0.0, self.episode.belt_speed)
                d.qvel[v + 3: v + 6] = 0.0

    def _package_in_hand(self) -> int:
        """Index of the package whose centre lies between the fingers, or -1."""
        d = self.data
        p_tcp = d.site_xpos[self.tcp_site]
        R = d.site_xmat[self.tcp_site].reshape(3, 3)
        best, best_dist = -1, np.inf
        for k in range(self.n_packages):
            rel = R.T @ (d.xpos[self.pkg_body[k]] - p_tcp)   # package centre in the hand frame
            if abs(rel[0]) < 0.025 and abs(rel[1]) < 0.03 and abs(rel[2]) < 0.03:
                if np.linalg.norm(rel) < best_dist:
                    best, best_dist = k, np.linalg.norm(rel)
        return best

    def _update_grasp(self):
        """Hand command -> finger target and weld. Closing with a package between the fingers
        welds it to the hand (fingers stop at its faces); opening releases it."""
        d = self.data
        half_width = self.cfg.package_half[0]   # the fingers close along world x
        finger = d.qpos[self.finger_qpos]
        if self.hand_command > 0.5:
            if self.held < 0 and finger < half_width + 0.004:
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
        m.eq_data[eq, 0:3] = 0.0
        m.eq_data[eq, 3:6] = rel_pos
        m.eq_data[eq, 6:10] = rel_quat
        m.eq_data[eq, 10] = 1.0
        d.eq_active[eq] = 1
        self.held = k
        self._ever_held.add(k)
        self.events["grasps"].append((self.frame, k))
        if k != 0:
            self.events["wrong_picks"] += 1
        if self.events["first_grasp_frame"] is None and k == 0:
            self.events["first_grasp_frame"] = self.frame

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
        obs = {"state": self.state(), "instruction": INSTRUCTION}
        if self.renderer is not None:
            obs["head"] = self.render("head")
            obs["wrist"] = self.render("wrist")
        return obs

    def tcp(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation (3, 3) of the point between the fingertips."""
        return self.data.site_xpos[self.tcp_site].copy(), self.data.site_xmat[self.tcp_site].reshape(3, 3).copy()

    def package_pos(self, k: int) -> np.ndarray:
        return self.data.xpos[self.pkg_body[k]].copy()

    def in_basket(self, k: int) -> bool:
        """Package k rests inside the basket walls and is not held."""
        x, y, z = self.package_pos(k)
        bx, by = self.cfg.basket_pos
        b = self.cfg.basket_half
        return k != self.held and abs(x - bx) < b and abs(y - by) < b and z < 0.1

    def outcome(self) -> dict:
        """Task metrics of the episode so far."""
        drops = sum(1 for k in self._ever_held if k != self.held and not self.in_basket(k))
        fps = self.cfg.control_hz
        g = self.events["first_grasp_frame"]
        return {
            "success": bool(self.in_basket(0)),
            "wrong_picks": int(self.events["wrong_picks"]),
            "drops": int(drops),
            "frames": int(self.frame),
            "cycle_time_s": self.frame / fps,
            "time_to_first_grasp_s": None if g is None else g / fps,
        }

    # -- 2D boxes in the head image ------------------------------------------------------
    def boxes(self, camera: str = "head") -> list[dict]:
        """Per-object 2D boxes in `camera`'s image, as an annotation export lists them:
        ``{"label", "id", "bbox": [x1, y1, x2, y2] (pixels, clipped), "visible"}``. Boxes are the
        projection of each object's geometry; `visible` is False when nothing of it falls in
        the image (its bbox is then null)."""
        objects = [("basket", "basket", self._annotation_geoms["basket"]),
                   ("arm", "arm", self._annotation_geoms["arm"]),
                   ("gripper", "gripper", self._annotation_geoms["gripper"])]
        for k in range(self.n_packages):
            label = "target_package" if k == 0 else "package"
            objects.append((label, f"package{k}", self._annotation_geoms[f"package{k}"]))
        return [self._project_box(label, oid, geoms, camera) for label, oid, geoms in objects]

    def _project_box(self, label, oid, geoms, camera) -> dict:
        m, d, S = self.model, self.data, self.cfg.image_size
        cam = m.camera(camera).id
        c = d.cam_xpos[cam]
        R = d.cam_xmat[cam].reshape(3, 3)                  # columns: camera x, y, z in world
        f = 0.5 * S / np.tan(0.5 * np.deg2rad(m.cam_fovy[cam]))
        corners = np.concatenate([_geom_corners(m, d, g) for g in geoms])   # (8G, 3)
        pc = (corners - c) @ R                             # (8G, 3) in the camera frame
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
            "Install an OpenGL stack: on Debian/Ubuntu `apt-get install libegl1 libgl1-mesa-dri` "
            "(EGL, the default here) or `apt-get install libosmesa6` and set MUJOCO_GL=osmesa. "
            "MUJOCO_GL is read when mujoco is first imported: set it in the environment if your "
            "program imports mujoco before simulate.py."
        ) from err


# ----------------------------------------------------------------------------------------------
# Inverse kinematics and the scripted teleoperator
# ----------------------------------------------------------------------------------------------

# The hand points down with the fingers closing across the belt (world x).
GRASP_ROT = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
HOME_TCP = np.array([0.32, 0.0, 0.42])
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
            e_rot = 0.5 * (np.cross(R[:, 0], R_des[:, 0]) + np.cross(R[:, 1], R_des[:, 1]) + np.cross(R[:, 2], R_des[:, 2]))
            err = np.concatenate([e_pos, e_rot])            # (6,)
            if np.linalg.norm(e_pos) < 1e-4 and np.linalg.norm(e_rot) < 1e-3:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, self.site)
            J = np.vstack([jacp[:, self.dadr], jacr[:, self.dadr]])       # (6, 7)
            JJt = J @ J.T + self.damping ** 2 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, err)            # (7,) damped least squares
            if rest is not None:                            # null-space pull toward `rest`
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


HOME_Q = _home_q()   # joint configuration of the home pose (TCP at HOME_TCP, pointing down)


@dataclass
class TeleopConfig:
    """How the scripted operator moves."""

    speed: float = 0.45           # max Cartesian TCP speed (m/s)
    gain: float = 0.35            # fraction of the remaining distance covered per frame
    hover: float = 0.10           # approach height above the package (m)
    lift_z: float = 0.30          # carry height of the TCP (m)
    jitter: float = 0.012         # std of the operator's hand tremor while waiting (rad)
    ramp_frames: int = 5          # the hand speeds up over this many frames when it starts moving
    release_frames: int = 8       # hold the open hand over the basket this long
    return_frames: int = 22       # joint-space return to home takes this many frames
    settle_frames: int = 3        # rest at home before the episode ends


class Teleoperator:
    """The scripted operator. It reads the simulator's true state (as a human sees the scene),
    commands joint targets through IK and logs its own phase per frame."""

    def __init__(self, world: ConveyorWorld, seed: int, cfg: TeleopConfig | None = None):
        self.w, self.cfg = world, cfg or TeleopConfig()
        self.rng = np.random.default_rng([seed, 7])
        self.ik = IK(world.model)
        # A human is not a metronome: per-episode pace and pause lengths.
        self.speed = self.cfg.speed * self.rng.uniform(0.85, 1.15)
        self.release_frames = self.cfg.release_frames + int(self.rng.integers(-1, 3))
        self.return_frames = self.cfg.return_frames + int(self.rng.integers(-3, 4))
        self.q_cmd = HOME_Q.copy()
        self.jitter = np.zeros(7)
        self.phase, self.sub = "WAIT", "wait"
        self.p_cmd = HOME_TCP.copy()
        self.counter = 0
        self.moving = 0               # frames since the hand started moving (for the speed ramp)
        self.done = False

    def _move_toward(self, goal, speed=None) -> np.ndarray:
        """One frame of smooth Cartesian motion: a fraction of the remaining distance, capped."""
        step = self.cfg.gain * (goal - self.p_cmd)
        cap = (speed or self.speed) / self.w.cfg.control_hz
        cap *= min(1.0, (self.moving + 1) / self.cfg.ramp_frames)   # a human accelerates smoothly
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
        w, cfg = self.w, self.cfg
        v = w.episode.belt_speed
        red = w.package_pos(0)
        hand = 0.0
        dt = 1.0 / w.cfg.control_hz
        if self.sub == "wait":
            # 1. WAIT: hold home with tremor until the red package is actionable.
            self.jitter = 0.85 * self.jitter + self.rng.normal(0, cfg.jitter * np.sqrt(1 - 0.85 ** 2), 7)
            q = HOME_Q + self.jitter
            if red[1] >= w.cfg.actionable_y:
                self.phase, self.sub = "ACT", "approach"
                self.q_cmd = q.copy()
                self.p_cmd = self.ik.fk(q)[0]
            else:
                return np.append(q, 0.0).astype(np.float32), "WAIT"
        if self.sub == "approach":
            # 2. ACT: intercept above the moving package, leading it by the remaining travel time.
            dist = np.linalg.norm(red[:2] - self.p_cmd[:2])
            lead = np.array([0.0, v * (0.3 + dist / self.speed), 0.0])
            goal = red + lead + [0, 0, cfg.hover]
            self._ik(self._move_toward(goal))
            if np.linalg.norm(red + [0, v * 0.3, cfg.hover] - self.p_cmd) < 0.02:
                self.sub = "descend"
        elif self.sub == "descend":
            goal = red + [0, v * 2 * dt, 0]
            self._ik(self._move_toward(goal, speed=0.3))
            tcp = w.tcp()[0]
            if abs(tcp[2] - red[2]) < 0.012 and np.linalg.norm(tcp[:2] - red[:2]) < 0.015:
                self.sub, self.counter = "grasp", 0
        elif self.sub == "grasp":
            hand = 1.0
            self._ik(self._move_toward(red + [0, v * 2 * dt, 0], speed=0.3))
            self.counter += 1
            if w.held == 0 and self.counter >= 2:
                self.sub = "lift"
            elif self.counter > 12:     # missed: open and approach again
                self.sub = "approach"
                hand = 0.0
        elif self.sub == "lift":
            hand = 1.0
            self._ik(self._move_toward(np.array([self.p_cmd[0], self.p_cmd[1], cfg.lift_z])))
            if self.p_cmd[2] > cfg.lift_z - 0.05:
                self.sub = "transport"
        elif self.sub == "transport":
            hand = 1.0
            bx, by = w.cfg.basket_pos
            goal = np.array([bx, by, cfg.lift_z - 0.05])
            self._ik(self._move_toward(goal))
            if np.linalg.norm(goal - w.tcp()[0]) < 0.02:
                self.phase, self.sub, self.counter = "RELEASE", "release", 0
                hand = 0.0      # the first RELEASE action opens the hand
        elif self.sub == "release":
            # 3. RELEASE: open over the basket and let the package drop.
            self.counter += 1
            if self.counter > self.release_frames:
                self.phase, self.sub, self.counter = "RETURN_HOME", "return", 0
                self.q_start = self.q_cmd.copy()
        if self.sub == "return":
            # 4. RETURN_HOME: minimum-jerk joint interpolation back to the home pose.
            self.counter += 1
            s = min(self.counter / self.return_frames, 1.0)
            s = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
            self.q_cmd = self.q_start + s * (HOME_Q - self.q_start)
            if self.counter >= self.return_frames + cfg.settle_frames:
                self.done = True
        return np.append(self.q_cmd, hand).astype(np.float32), self.phase


# ----------------------------------------------------------------------------------------------
# Episodes and the command line
# ----------------------------------------------------------------------------------------------

def run_expert_episode(world: ConveyorWorld, seed: int, record: bool = False, frames=None) -> dict:
    """One teleoperated episode. With `record`, returns the per-frame observations, actions,
    teleoperator phases and head-camera boxes as well."""
    obs = world.reset(seed)
    op = Teleoperator(world, seed)
    rec = {"state": [], "action": [], "head": [], "wrist": [], "phase": [], "boxes": []}
    while not op.done and world.frame < world.cfg.max_frames:
        action, phase = op.act()
        if record:
            rec["state"].append(obs["state"])
            rec["action"].append(action)
            rec["head"].append(obs["head"])
            rec["wrist"].append(obs["wrist"])
            rec["phase"].append(PHASES.index(phase))
            rec["boxes"].append(world.boxes())
        if frames is not None:
            frames.append((obs["head"], obs["wrist"], phase))
        obs = world.step(action)
    out = world.outcome()
    out["seed"] = seed
    out["belt_speed"] = world.episode.belt_speed
    if record:
        out["record"] = {k: (np.stack(v) if k != "boxes" else v) for k, v in rec.items()}
    return out


class PolicyError(RuntimeError):
    """A policy produced an action the world cannot execute (NaN, wrong shape)."""


def run_policy_episode(world: ConveyorWorld, policy, seed: int, execute_steps: int | None = None,
                       frames=None, home_tol: float = 0.06) -> dict:
    """Closed loop (Sec. 4.2, beyond the paper's replay): the policy sees the rendered cameras
    and the simulated state, predicts a chunk of H actions, and the world executes the first
    `execute_steps` of them (all H by default, as in the paper), then the policy is asked again.

    `policy.predict(obs) -> (chunk (H, 8) joint targets + hand, plan (H,) phase ids or None)`.
    The episode ends when the red package lies in the basket and the hand is back home
    (within `home_tol` m), when the red package is lost (off the belt's end or on the floor),
    after `world.cfg.max_frames` frames, or when the policy outputs a non-finite action (a
    failure with a message, not an exception)."""
    obs = world.reset(seed)
    if hasattr(policy, "reset"):
        policy.reset()
    error = None
    while world.frame < world.cfg.max_frames:
        chunk, plan = policy.predict(obs)
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[1] != 8 or not np.all(np.isfinite(chunk)):
            error = (f"policy output at frame {world.frame} is not a finite (H, 8) chunk "
                     f"(shape {chunk.shape}, {int(np.sum(~np.isfinite(chunk)))} non-finite values)")
            break
        k = len(chunk) if execute_steps is None else min(execute_steps, len(chunk))
        for h in range(k):
            if frames is not None:
                frames.append((obs["head"], obs["wrist"], plan, h))
            obs = world.step(chunk[h])
            if world.frame >= world.cfg.max_frames:
                break
        red = world.package_pos(0)
        if world.in_basket(0) and np.linalg.norm(world.tcp()[0] - HOME_TCP) < home_tol:
            break
        if world.held != 0 and (red[1] > 1.05 or red[2] < 0.0):
            break
    out = world.outcome()
    out.update(seed=seed, belt_speed=world.episode.belt_speed, error=error)
    if error:
        out["success"] = False
    return out


def run_replay_episode(world: ConveyorWorld, policy, seed: int, head: np.ndarray, wrist: np.ndarray,
                       demo_state: np.ndarray, execute_steps: int | None = None) -> dict:
    """The paper's MuJoCo check (Sec. 4.2): the policy sees the *recorded* head and wrist images
    of a demonstration (head, wrist: (T, S, S, 3)) with the *simulated* robot's joint and hand
    state, predicts a chunk, the simulated robot executes it, and so on to the recording's end.
    Returns the joint tracking error against the demonstration's state (rad) and the phase
    plan over time (the plan's entry for each executed frame)."""
    obs = world.reset(seed)
    if hasattr(policy, "reset"):
        policy.reset()
    T = len(demo_state)
    q_sim = np.zeros((T, 8), np.float32)
    plan_at = np.full(T, -1, np.int64)
    t, error = 0, None
    while t < T:
        chunk, plan = policy.predict({"head": head[t], "wrist": wrist[t], "state": obs["state"],
                                      "instruction": obs["instruction"]})
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[1] != 8 or not np.all(np.isfinite(chunk)):
            error = f"policy output at frame {t} is not a finite (H, 8) chunk"
            break
        k = len(chunk) if execute_steps is None else min(execute_steps, len(chunk))
        for h in range(min(k, T - t)):
            q_sim[t] = obs["state"]
            if plan is not None:
                plan_at[t] = int(plan[h])
            obs = world.step(chunk[h])
            t += 1
    done = t
    err = np.abs(q_sim[:done, :7] - demo_state[:done, :7])               # (T, 7) radians
    return {"seed": seed, "frames": int(done), "error": error,
            "tracking_mae_rad": float(err.mean()) if done else float("nan"),
            "tracking_max_rad": float(err.max()) if done else float("nan"),
            "hand_state_mae": float(np.abs(q_sim[:done, 7] - demo_state[:done, 7]).mean()) if done else float("nan"),
            "plan": plan_at.tolist(), "sim_state": q_sim[:done].tolist()}


def summarize(results: list[dict]) -> dict:
    ok = [r for r in results if r["success"]]
    grasp = [r["time_to_first_grasp_s"] for r in results if r["time_to_first_grasp_s"] is not None]
    return {
        "episodes": len(results),
        "success_rate": len(ok) / max(len(results), 1),
        "wrong_picks": sum(r["wrong_picks"] for r in results),
        "drops": sum(r["drops"] for r in results),
        "mean_cycle_time_s": float(np.mean([r["cycle_time_s"] for r in ok])) if ok else None,
        "mean_time_to_first_grasp_s": float(np.mean(grasp)) if grasp else None,
    }


PHASE_COLORS = ((150, 150, 150), (240, 150, 40), (60, 190, 80), (70, 130, 230))  # per phase id


def write_video(path: Path, frames: list, fps: float, scale: int = 4):
    """MP4 of head | wrist side by side (upscaled), a text line on top, and, where a frame
    carries a phase plan, the predicted plan as a strip of H coloured cells below (the cell of
    the action being executed outlined). `frames`: dicts with head, wrist, text and optionally
    plan (H phase ids) and h (position being executed)."""
    import av
    from PIL import Image, ImageDraw

    path.parent.mkdir(parents=True, exist_ok=True)
    S = frames[0]["head"].shape[0] * scale
    top, strip = 24, 22
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=int(fps))
        stream.width, stream.height, stream.pix_fmt = 2 * S, top + S + strip, "yuv420p"
        for f in frames:
            canvas = np.zeros((top + S + strip, 2 * S, 3), np.uint8)
            canvas[top:top + S, :S] = f["head"].repeat(scale, 0).repeat(scale, 1)
            canvas[top:top + S, S:] = f["wrist"].repeat(scale, 0).repeat(scale, 1)
            img = Image.fromarray(canvas)
            draw = ImageDraw.Draw(img)
            draw.text((6, 5), f["text"], fill=(255, 255, 255))
            plan = f.get("plan")
            if plan is not None:
                w = 2 * S / len(plan)
                for j, z in enumerate(plan):
                    box = (j * w + 1, top + S + 3, (j + 1) * w - 1, top + S + strip - 3)
                    outline = (255, 255, 255) if j == f.get("h") else None
                    draw.rectangle(box, fill=PHASE_COLORS[int(z) % len(PHASE_COLORS)], outline=outline, width=2)
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.asarray(img), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


class TrainedPolicy:
    """A stage-2 run folder (<runs>/<preset>/actions/<method>/seed<k>, from train_actions.py) as
    a policy for this world: images and state in, an unnormalized (H, 8) chunk and the planner's
    phase plan out (10 Euler steps, prefix and plan computed once per chunk)."""

    def __init__(self, folder: Path, world_cfg: WorldConfig, seed: int = 0, device: str = "cpu"):
        import torch

        import data
        import phaseplan as pp

        folder = Path(folder)
        if not ((folder / "summary.json").is_file() and (folder / "weights.pt").is_file()):
            raise SimulationError(f"no trained policy in {folder}: train one with "
                                  f"`python train_planner.py` then `python train_actions.py` "
                                  f"(add --preset P --method M --seed K to match the folder)")
        record = json.loads((folder / "config.json").read_text())
        self.cfg = pp.ModelConfig(**record["model"])
        if self.cfg.method == "oracle":
            raise SimulationError(f"{folder}: the oracle reads ground-truth future phases and cannot drive the robot")
        for name, ours, theirs in (("camera size", world_cfg.image_size, self.cfg.image_size),
                                   ("action width", 8, self.cfg.d_a), ("state width", 8, self.cfg.d_s)):
            if ours != theirs:
                raise SimulationError(f"{folder} was trained for {name} {theirs}, this world has {name} {ours} "
                                      f"(set --image-size {theirs} or use a run of this world)")
        self.torch, self.device = torch, device
        self.model = pp.PhasePlanModel(self.cfg)
        self.model.load_state_dict(torch.load(folder / "weights.pt", map_location=device, weights_only=True))
        self.model.to(device).eval()
        self.norm = data.QuantileNormalizer.from_json(json.loads((folder.parents[2] / "normalizer.json").read_text()))
        self.tokens, self.token_mask = pp.tokenize(INSTRUCTION, self.cfg.vocab, self.cfg.max_tokens)
        self.seed, self.name = seed, f"{self.cfg.method}/{folder.name}"
        self.reset()

    def reset(self):
        self.generator = self.torch.Generator().manual_seed(self.seed)   # the same noise every episode

    def predict(self, obs):
        torch = self.torch
        image = lambda x: torch.from_numpy(np.ascontiguousarray(x)).permute(2, 0, 1)[None].float() / 127.5 - 1
        state = self.norm.normalize(obs["state"], "state").astype(np.float32)
        batch = {"head": image(obs["head"]), "wrist": image(obs["wrist"]),
                 "state": torch.from_numpy(state)[None], "tokens": self.tokens, "token_mask": self.token_mask}
        batch = {k: v.to(self.device) for k, v in batch.items()}
        with torch.inference_mode():
            A = self.model.sample_actions(batch, generator=self.generator)[0].cpu().numpy()   # (H, d_a)
            plan = None
            if self.model.planner is not None:
                plan = self.model.predict_phases(batch)[0].argmax(-1).cpu().numpy()       # (H,)
        return self.norm.unnormalize(A, "action"), plan


def _policy_folder(name: str, runs: Path, preset: str, seed: int) -> Path:
    """A method name (-> <runs>/<preset>/actions/<name>/seed<seed>) or a run folder path."""
    path = Path(name)
    return path if path.exists() or "/" in name else runs / preset / "actions" / name / f"seed{seed}"


def _print_table(summaries: dict):
    """One column per policy."""
    rows = [("episodes", lambda s: str(s["episodes"])),
            ("success rate", lambda s: f"{100 * s['success_rate']:.1f}%"),
            ("wrong picks", lambda s: str(s["wrong_picks"])), ("drops", lambda s: str(s["drops"])),
            ("mean cycle time (s)", lambda s: _fmt(s["mean_cycle_time_s"])),
            ("mean time to first grasp (s)", lambda s: _fmt(s["mean_time_to_first_grasp_s"]))]
    if any("policy_errors" in s for s in summaries.values()):
        rows.append(("episodes ended by a policy error", lambda s: str(s.get("policy_errors", "-"))))
    width = max(len(r[0]) for r in rows)
    cols = [max(len(n), 8) for n in summaries]
    print("-" * (width + 2 + sum(c + 2 for c in cols)))
    print(f"{'policy':<{width}}  " + "  ".join(f"{n:>{c}}" for n, c in zip(summaries, cols)))
    for label, fn in rows:
        print(f"{label:<{width}}  " + "  ".join(f"{fn(s):>{c}}" for s, c in zip(summaries.values(), cols)))
    print("-" * (width + 2 + sum(c + 2 for c in cols)))


def _fmt(x):
    return "-" if x is None else f"{x:.2f}"


def _closed_loop(args, cfg: WorldConfig) -> dict:
    """Every policy of --policy on the same seeds; one table; one video of the first policy."""
    world = ConveyorWorld(cfg)
    names = [n for n in args.policy.split(",") if n]
    policies = {n: None if n == "expert" else TrainedPolicy(_policy_folder(n, args.runs, args.preset, args.policy_seed),
                                                              cfg, seed=args.policy_seed, device=args.device)
                for n in names}
    video = args.video if args.video is not None else args.out / f"rollout_{Path(names[0]).name}.mp4"
    frames, results = [], {}
    for n, policy in policies.items():
        results[n] = []
        for i in range(args.episodes):
            seed = args.seed + i
            grab = [] if n == names[0] and args.video != Path("none") else None
            if policy is None:
                r = run_expert_episode(world, seed, frames=grab)
                grab = [{"head": h, "wrist": w, "text": ph} for h, w, ph in (grab or [])]
            else:
                r = run_policy_episode(world, policy, seed, args.execute_steps, frames=grab)
                grab = [{"head": h, "wrist": w, "plan": plan, "h": k,
                         "text": "" if plan is None else PHASES[int(plan[k])]} for h, w, plan, k in (grab or [])]
            tag = "success" if r["success"] else "failure"
            frames += [dict(f, text=f"{n} seed {seed}  {f['text']}  [{tag}]") for f in grab]
            results[n].append(r)
            note = f"  error: {r['error']}" if r.get("error") else ""
            print(f"{n:<12} episode {i:3d}  seed {seed:6d}  success={int(r['success'])}  wrong_picks={r['wrong_picks']}  "
                  f"drops={r['drops']}  frames={r['frames']:3d}  grasp={_fmt(r['time_to_first_grasp_s'])}s{note}", flush=True)
    summaries = {}
    for n, rs in results.items():
        summaries[n] = summarize(rs)
        if policies[n] is not None:
            summaries[n]["policy_errors"] = sum(1 for r in rs if r.get("error"))
    _print_table(summaries)
    if frames:
        write_video(video, frames, cfg.control_hz)
        print(f"wrote {video}")
    return {"mode": "closed_loop", "policies": names, "execute_steps": args.execute_steps,
            "summary": summaries, "episodes": results}


def _replay(args, cfg: WorldConfig) -> dict:
    """Validation episodes of the run's dataset: recorded images, simulated state (Sec. 4.2)."""
    import data

    folder = _policy_folder(args.run, args.runs, args.preset, args.policy_seed)
    policy = TrainedPolicy(folder, cfg, seed=args.policy_seed, device=args.device)
    record = json.loads((folder / "config.json").read_text())
    root = Path(record["dataset"]["root"])
    split = json.loads((folder.parents[2] / "split.json").read_text())
    demos = data.load_demonstrations(root)
    seeds = {m["episode_index"]: m["seed"] for m in map(json.loads, (root / data.EPISODES_FILE).read_text().splitlines())}
    world, results = ConveyorWorld(cfg), []
    for i in split["val"][: args.episodes]:
        ep = demos.episodes[i]
        r = run_replay_episode(world, policy, seeds[ep.episode_index], ep.images[data.IMAGE_KEYS[0]],
                               ep.images[data.IMAGE_KEYS[1]], ep.state, args.execute_steps)
        plan, lab = np.asarray(r["plan"][: r["frames"]]), demos.labels[i][: r["frames"]]
        r["plan_accuracy"] = float((plan == lab).mean()) if plan.min() >= 0 else None
        r["episode_index"] = ep.episode_index
        results.append(r)
        acc = "-" if r["plan_accuracy"] is None else f"{100 * r['plan_accuracy']:.1f}%"
        print(f"episode {ep.episode_index:4d}  frames {r['frames']:3d}  joint tracking MAE {r['tracking_mae_rad']:.4f} rad  "
              f"(max {r['tracking_max_rad']:.3f})  executed-plan phase accuracy {acc}", flush=True)
    summary = {"episodes": len(results),
               "tracking_mae_rad": float(np.mean([r["tracking_mae_rad"] for r in results])) if results else None,
               "plan_accuracy": (float(np.mean([r["plan_accuracy"] for r in results]))
                                 if results and all(r["plan_accuracy"] is not None for r in results) else None)}
    print(f"replay {policy.name}: {summary['episodes']} validation episodes, mean joint tracking MAE "
          f"{_fmt(summary['tracking_mae_rad'])} rad, executed-plan accuracy {_fmt(summary['plan_accuracy'])}")
    return {"mode": "replay", "run": str(folder), "summary": summary,
            "episodes": [{k: v for k, v in r.items() if k != "sim_state"} for r in results]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", choices=["closed_loop", "replay"], default="closed_loop",
                   help="closed_loop: the policy sees the rendered cameras; replay: recorded validation images")
    p.add_argument("--policy", default="phaseplan",
                   help="comma-separated: expert (the teleoperator), a method name (<runs>/<preset>/actions/<name>/"
                        "seed<policy-seed>) or a run folder")
    p.add_argument("--run", default="phaseplan", help="replay mode: the policy to replay (method name or folder)")
    p.add_argument("--preset", default="default")
    p.add_argument("--runs", type=Path, default=Path("runs"))
    p.add_argument("--policy-seed", type=int, default=0, help="training seed of the run to load; also its noise seed")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=100_000,
                   help="episode i uses world seed seed + i (the datasets use seeds from 0: these are disjoint)")
    p.add_argument("--execute-steps", type=int, default=None,
                   help="actions executed per predicted chunk (default: all H, as in the paper)")
    p.add_argument("--video", type=Path, default=None, help="MP4 of the first policy's episodes ('none': no video)")
    p.add_argument("--out", type=Path, default=None, help="folder for summary.json (default <runs>/<preset>/simulate)")
    p.add_argument("--image-size", type=int, default=WorldConfig.image_size)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    args.out = args.out or args.runs / args.preset / "simulate"

    cfg = WorldConfig(image_size=args.image_size)
    t0 = time.time()
    payload = _replay(args, cfg) if args.mode == "replay" else _closed_loop(args, cfg)
    payload.update(world=dataclasses.asdict(cfg), seed=args.seed, wall_time_s=time.time() - t0)
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / ("replay.json" if args.mode == "replay" else "summary.json")
    out.write_text(json.dumps(payload, indent=2, default=float))
    print(f"wrote {out}")
    return payload


if __name__ == "__main__":
    try:
        main()
    except SimulationError as err:
        sys.exit(f"error: {err}")
