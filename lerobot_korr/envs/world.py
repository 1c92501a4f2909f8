"""The MuJoCo world: physics options, the table, cameras and the arm, with a task's furniture pieces.

The world knows nothing about tasks beyond the MJCF fragments a task hands it (see `tasks/`).

Physics settings were chosen so that an RL agent cannot cheat contacts: a 2 ms step with the
implicit-fast integrator, elliptic friction cones with impratio 10, and stiff (solref 4-5 ms),
condim-4 contacts on the finger pads and the parts. Softer defaults let a misaligned peg
squeeze through a socket edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_korr.envs import franka

TIMESTEP = 0.002

# Collision classes as bits: a pair collides when (contype_a & conaffinity_b) | (contype_b & conaffinity_a).
WORLD_BIT = 1  # table plane and the fixed fixture
ROBOT_BIT = 2
PART_BIT = 4  # movable pieces held by the gripper (legs, bulbs, ...)
SUPPORT_BIT = 8  # the invisible slab under a tabletop that rests on the table
SHELL_BIT = 16  # a tabletop's visible plate and socket collars
FLOOR_BIT = 32  # a socket's floor, removed when a part engages its thread

ROBOT_AFFINITY = WORLD_BIT | PART_BIT | SHELL_BIT
PART_AFFINITY = WORLD_BIT | PART_BIT | SHELL_BIT | FLOOR_BIT | ROBOT_BIT
SUPPORT_AFFINITY = WORLD_BIT


@dataclass(frozen=True)
class PieceXML:
    """MJCF fragments a task contributes to the world."""

    bodies: str
    equalities: str = ""
    defaults: str = ""


# Render quality: `<visual><quality>` attributes. MuJoCo's shadow pass and 4x multisampling dominate the
# cost of a frame when OpenGL runs on the CPU (EGL on Mesa's llvmpipe): "pretty" keeps them (the
# README's picture, videos for people), "fast" drops both and renders a 128x128 frame 12x faster
# (`benchmarks/bench_render.py`, `results/bench_render_2core.txt`).
RENDER_QUALITIES = {
    "fast": 'shadowsize="0" offsamples="0"',
    "pretty": 'shadowsize="1024" offsamples="4"',
}


def check_render_quality(render_quality: str) -> str:
    if render_quality not in RENDER_QUALITIES:
        raise ValueError(
            f"Unknown render_quality {render_quality!r}; valid: {', '.join(RENDER_QUALITIES)} "
            "(fast: no shadows or anti-aliasing, for CPUs; pretty: shadows and 4x multisampling)"
        )
    return render_quality


def world_xml(
    pieces: PieceXML, render_width: int = 128, render_height: int = 128, render_quality: str = "fast"
) -> str:
    quality = RENDER_QUALITIES[check_render_quality(render_quality)]
    return f"""
<mujoco model="furniture_world">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"
          noslip_iterations="0">
    <flag multiccd="enable"/>
  </option>
  <size memory="2M"/>
  <visual>
    <global offwidth="{max(render_width, 640)}" offheight="{max(render_height, 480)}"/>
    <quality {quality}/>
  </visual>
  <default>
    <default class="robot">
      <geom contype="{ROBOT_BIT}" conaffinity="{ROBOT_AFFINITY}" rgba="0.92 0.92 0.95 1" condim="3"
            solref="0.005 1"/>
    </default>
    <default class="finger_pad">
      <geom contype="{ROBOT_BIT}" conaffinity="{ROBOT_AFFINITY}" condim="4" friction="1.2 0.02 0.0001"
            solref="0.004 1" solimp="0.95 0.99 0.001" rgba="0.25 0.25 0.25 1"/>
    </default>
    <default class="part">
      <geom contype="{PART_BIT}" conaffinity="{PART_AFFINITY}" condim="4" friction="0.8 0.01 0.0001"
            solref="0.004 1" solimp="0.95 0.99 0.001"/>
    </default>
    <default class="shell">
      <geom contype="{SHELL_BIT}" conaffinity="0" condim="4" friction="0.6 0.01 0.0001" solref="0.004 1"
            solimp="0.95 0.99 0.001" rgba="0.85 0.72 0.52 1"/>
    </default>
    <default class="support">
      <geom contype="{SUPPORT_BIT}" conaffinity="{SUPPORT_AFFINITY}" condim="3" friction="0.5 0.005 0.0001"
            solref="0.005 1" rgba="0 0 0 0" group="3"/>
    </default>
    <default class="floor">
      <geom contype="{FLOOR_BIT}" conaffinity="0" condim="3" solref="0.004 1" rgba="0.5 0.4 0.3 1"/>
    </default>
    <default class="fixture">
      <geom contype="{WORLD_BIT}" conaffinity="0" condim="3" friction="0.3 0.005 0.0001" solref="0.004 1"
            rgba="0.3 0.35 0.45 1"/>
    </default>
    {pieces.defaults}
  </default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.65 0.78" rgb2="0.15 0.18 0.22"
             width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.78 0.78 0.76" rgb2="0.72 0.72 0.70"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8" reflectance="0"/>
  </asset>
  <worldbody>
    <light pos="0.5 0 1.5" dir="0 0 -1" directional="true" diffuse="0.7 0.7 0.7"/>
    <light pos="1.2 -0.8 1.0" dir="-0.6 0.5 -0.6" diffuse="0.3 0.3 0.3"/>
    <geom name="table" type="plane" size="0.9 0.7 0.01" pos="0.45 0 0" material="table"
          contype="{WORLD_BIT}" conaffinity="0" condim="3" friction="0.5 0.005 0.0001"/>
    <camera name="front" pos="1.25 -0.0 0.55" xyaxes="0 1 0 -0.42 0 0.91" fovy="45"/>
    <camera name="overview" pos="1.1 -0.75 0.75" xyaxes="0.6 0.8 0 -0.42 0.32 0.85" fovy="45"/>
    {franka.franka_body_xml("robot")}
    {pieces.bodies}
  </worldbody>
  <equality>
    {franka.franka_equality_xml()}
    {pieces.equalities}
  </equality>
  <actuator>
    {franka.franka_actuator_xml()}
  </actuator>
</mujoco>
"""


class World:
    """A compiled world: the MuJoCo model and data, with the arm's addresses looked up once."""

    def __init__(
        self,
        pieces: PieceXML,
        render_width: int = 128,
        render_height: int = 128,
        render_quality: str = "fast",
    ):
        self.model = mujoco.MjModel.from_xml_string(
            world_xml(pieces, render_width, render_height, render_quality)
        )
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in franka.JOINT_NAMES])
        self.arm_dof_adr = np.array([m.jnt_dofadr[m.joint(n).id] for n in franka.JOINT_NAMES])
        self.finger_qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in franka.FINGER_JOINTS])
        self.tcp_site = m.site("tcp").id
        self.gripper_actuator = m.actuator("gripper").id
        self.arm_actuators = np.array([m.actuator(f"act{i}").id for i in range(1, 8)])
        self.n_substeps = 0

    def body_pose(self, body_id: int) -> np.ndarray:
        """Position (3) and quaternion (4, w first) of a body in the world frame."""
        return np.concatenate([self.data.xpos[body_id], self.data.xquat[body_id]])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self.tcp_site].copy(), self.data.site_xmat[self.tcp_site].reshape(
            3, 3
        ).copy()

    def tcp_velocity(self) -> np.ndarray:
        """Linear (3) and angular (3) velocity of the gripper centre in the world frame."""
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.tcp_site, vel, 0)
        return np.concatenate([vel[3:], vel[:3]])

    def gripper_width(self) -> float:
        return float(self.data.qpos[self.finger_qpos_adr].sum())

    def set_arm(self, qpos: np.ndarray, finger: float) -> None:
        self.data.qpos[self.arm_qpos_adr] = qpos
        self.data.qvel[self.arm_dof_adr] = 0.0
        self.data.qpos[self.finger_qpos_adr] = finger
        self.data.ctrl[self.arm_actuators] = qpos
        self.data.ctrl[self.gripper_actuator] = finger
