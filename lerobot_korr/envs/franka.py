"""A Franka Emika Panda arm with its parallel gripper, authored as MJCF from Franka's published kinematics.

The kinematic chain follows Franka's documented (modified) DH parameters: the joint frames,
offsets (0.333, 0.316, 0.0825, 0.384, 0.088, 0.107 m) and joint limits are the robot's.
Link masses are the published nominal ones; inertias are diagonal approximations, which is
enough because the joints are gravity compensated and position controlled. Collision shapes
are primitives (capsules, boxes), so no mesh asset is needed; rendering shows the same shapes.

Collision classes are bitmasks shared with the world (see `world.py`): the arm collides with the
table, the fixture and the parts, never with itself.
"""

from __future__ import annotations

import numpy as np

JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")

# Franka's joint limits (rad).
JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])

# A comfortable posture with the gripper pointing down over the table in front of the robot.
HOME_QPOS = np.array([0.0, -0.25, 0.0, -2.25, 0.0, 2.0, np.pi / 4])

FINGER_MAX = 0.04  # each finger travels 0-40 mm, so the gripper opens 0-80 mm
TCP_OFFSET = 0.0934  # from the hand frame to the middle of the finger pads, along the hand's z

# Position-actuator gains (N·m/rad) and torque limits (N·m) per joint.
_KP = (4500, 4500, 3500, 3500, 2000, 2000, 2000)
_KV = (450, 450, 350, 350, 200, 200, 200)
_TORQUE = (87, 87, 87, 87, 12, 12, 12)


def _joint(i: int) -> str:
    lo, hi = JOINT_LOWER[i - 1], JOINT_UPPER[i - 1]
    return f'<joint name="joint{i}" axis="0 0 1" range="{lo} {hi}" armature="0.1" damping="1"/>'


def franka_body_xml(robot_class: str) -> str:
    """The arm's body tree, to be placed in a worldbody; `robot_class` is the default class of its geoms."""
    return f"""
<body name="link0" childclass="{robot_class}">
  <inertial pos="-0.041 0 0.05" mass="0.63" diaginertia="0.003 0.003 0.003"/>
  <geom name="link0_vis" type="cylinder" size="0.06 0.07" pos="0 0 0.07" contype="0" conaffinity="0"
        rgba="0.95 0.95 0.95 1"/>
  <body name="link1" pos="0 0 0.333" gravcomp="1">
    <inertial pos="0 -0.032 -0.07" mass="4.97" diaginertia="0.70 0.70 0.009"/>
    {_joint(1)}
    <geom type="capsule" fromto="0 0 -0.2 0 0 -0.02" size="0.06"/>
    <body name="link2" quat="1 -1 0 0" gravcomp="1">
      <inertial pos="0 -0.07 0.03" mass="0.646" diaginertia="0.008 0.028 0.025"/>
      {_joint(2)}
      <geom type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
      <geom type="capsule" fromto="0 -0.04 0 0 -0.2 0" size="0.06"/>
      <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
        <inertial pos="0.027 0.039 -0.066" mass="3.228" diaginertia="0.037 0.036 0.011"/>
        {_joint(3)}
        <geom type="capsule" fromto="0 0 -0.12 0 0 -0.02" size="0.055"/>
        <geom type="capsule" fromto="0 0 0 0.0825 0 0" size="0.055"/>
        <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
          <inertial pos="-0.053 0.104 0.027" mass="3.587" diaginertia="0.026 0.019 0.029"/>
          {_joint(4)}
          <geom type="capsule" fromto="0 0 -0.05 0 0 0.05" size="0.055"/>
          <geom type="capsule" fromto="0 0 0 -0.0825 0.08 0" size="0.055"/>
          <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
            <inertial pos="-0.012 0.041 -0.038" mass="1.225" diaginertia="0.036 0.029 0.009"/>
            {_joint(5)}
            <geom type="capsule" fromto="0 0.03 -0.26 0 0.06 -0.1" size="0.05"/>
            <geom type="capsule" fromto="0 0 -0.08 0 0 0.0" size="0.055"/>
            <body name="link6" quat="1 1 0 0" gravcomp="1">
              <inertial pos="0.06 -0.014 -0.01" mass="1.666" diaginertia="0.002 0.004 0.005"/>
              {_joint(6)}
              <geom type="capsule" fromto="0 0 -0.04 0 0 0.01" size="0.05"/>
              <geom type="capsule" fromto="0 0 0 0.088 0 0" size="0.045"/>
              <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                <inertial pos="0.01 0.01 0.08" mass="0.735" diaginertia="0.012 0.01 0.005"/>
                {_joint(7)}
                <geom type="capsule" fromto="0 0 -0.02 0 0 0.07" size="0.045"/>
                <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                  <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.0025 0.0005 0.0023"/>
                  <geom name="hand_box" type="box" size="0.025 0.1 0.025" pos="0 0 0.03"/>
                  <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.005" rgba="1 0 0 0.5" group="4"/>
                  <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                    <inertial pos="0 0.01 0.02" mass="0.015" diaginertia="2.4e-6 2.4e-6 1e-6"/>
                    <joint name="finger_joint1" type="slide" axis="0 1 0" range="0 {FINGER_MAX}"
                           armature="0.01" damping="2"/>
                    <geom name="left_pad" class="finger_pad" type="box" size="0.01 0.005 0.02"
                          pos="0 0.005 0.035"/>
                  </body>
                  <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" gravcomp="1">
                    <inertial pos="0 0.01 0.02" mass="0.015" diaginertia="2.4e-6 2.4e-6 1e-6"/>
                    <joint name="finger_joint2" type="slide" axis="0 1 0" range="0 {FINGER_MAX}"
                           armature="0.01" damping="2"/>
                    <geom name="right_pad" class="finger_pad" type="box" size="0.01 0.005 0.02"
                          pos="0 0.005 0.035"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>
"""


def franka_actuator_xml() -> str:
    """Joint position servos and a force-limited gripper servo on the coupled fingers."""
    arm = "\n".join(
        f'<general name="act{i}" joint="joint{i}" biastype="affine" gainprm="{kp}" biasprm="0 -{kp} -{kv}" '
        f'ctrlrange="{JOINT_LOWER[i - 1]} {JOINT_UPPER[i - 1]}" forcerange="-{tau} {tau}"/>'
        for i, (kp, kv, tau) in enumerate(zip(_KP, _KV, _TORQUE, strict=True), start=1)
    )
    # The servo targets one finger; the other follows through the equality, as Franka's mechanism does.
    # 70 N continuous force is Franka's gripper rating.
    gripper = (
        '<general name="gripper" joint="finger_joint1" biastype="affine" gainprm="2000" '
        'biasprm="0 -2000 -40" '
        f'ctrlrange="0 {FINGER_MAX}" forcerange="-70 70"/>'
    )
    return arm + "\n" + gripper


def franka_equality_xml() -> str:
    return (
        '<joint joint1="finger_joint2" joint2="finger_joint1" polycoef="0 1 0 0 0" '
        'solref="0.004 1" solimp="0.99 0.999 0.001"/>'
    )


def franka_standalone_xml() -> str:
    """The arm alone (no world), used by the IK controller for kinematics only."""
    return f"""
<mujoco model="panda_kinematics">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="robot"><geom contype="0" conaffinity="0"/></default>
    <default class="finger_pad"><geom contype="0" conaffinity="0"/></default>
  </default>
  <worldbody>{franka_body_xml("robot")}</worldbody>
</mujoco>
"""
