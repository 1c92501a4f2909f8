"""Differential inverse kinematics: absolute end-effector pose targets to joint position targets.

A damped least-squares solver on a kinematics-only copy of the arm, warm-started from its previous
solution, with a null-space pull toward the home posture and joint limits enforced by clamping.
It runs a few Newton-like iterations per 10 Hz control step; `benchmarks/bench_ik.py` compares it
with mink side by side (accuracy and time).
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_korr.envs import franka


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotation vector of target @ current.T (world frame), the axis-angle that takes current to target."""
    q_t, q_c, q_err = np.empty(4), np.empty(4), np.empty(4)
    mujoco.mju_mat2Quat(q_t, target.ravel())
    mujoco.mju_mat2Quat(q_c, current.ravel())
    mujoco.mju_negQuat(q_c, q_c)
    mujoco.mju_mulQuat(q_err, q_t, q_c)
    vel = np.empty(3)
    mujoco.mju_quat2Vel(vel, q_err, 1.0)
    return vel


class DifferentialIK:
    """Solve for joint targets that put the gripper centre (`tcp` site) at a pose."""

    def __init__(
        self,
        iterations: int = 4,
        damping: float = 0.03,
        nullspace_gain: float = 0.2,
        max_joint_step: float = 0.35,
        rotation_weight: float = 0.5,
    ):
        self.model = mujoco.MjModel.from_xml_string(franka.franka_standalone_xml())
        self.data = mujoco.MjData(self.model)
        self.site = self.model.site("tcp").id
        self.iterations = iterations
        self.damping = damping
        self.nullspace_gain = nullspace_gain
        self.max_joint_step = max_joint_step
        # Metres and radians weigh differently; 0.5 m/rad trades 1 cm of position for ~1 degree.
        self.weights = np.array([1.0, 1.0, 1.0, rotation_weight, rotation_weight, rotation_weight])
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))
        self.q = franka.HOME_QPOS.copy()

    def reset(self, qpos: np.ndarray) -> None:
        self.q = np.asarray(qpos, dtype=float).copy()

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.data.qpos[:7] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()

    def solve(self, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Joint targets (7) for a TCP position (3) and rotation (3x3); kept as the next warm start."""
        q = self.q.copy()
        start = q.copy()
        for _ in range(self.iterations):
            p, r = self.forward(q)
            err = np.concatenate([pos - p, rotation_error(rot, r)]) * self.weights
            if np.linalg.norm(err) < 1e-5:
                break
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site)
            jac = np.vstack([self._jacp[:, :7], self._jacr[:, :7]]) * self.weights[:, None]
            jjt = jac @ jac.T + (self.damping**2) * np.eye(6)
            dq = jac.T @ np.linalg.solve(jjt, err)
            # Posture task in the Jacobian's null space keeps the redundant elbow away from its limits.
            # The projector uses the undamped pseudo-inverse so the posture pull cannot leak into the pose.
            null = np.eye(7) - np.linalg.pinv(jac) @ jac
            dq += null @ (self.nullspace_gain * (franka.HOME_QPOS - q))
            q = np.clip(q + dq, franka.JOINT_LOWER, franka.JOINT_UPPER)
        step = np.clip(q - start, -self.max_joint_step, self.max_joint_step)
        self.q = start + step
        return self.q.copy()
