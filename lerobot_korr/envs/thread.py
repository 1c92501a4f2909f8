"""Screw threads that take real turning.

Each socket's hidden nut has a slide and a spin joint coupled by `slide = pitch / 2pi * spin`, so it
descends only while it turns; friction on the spin keeps a push from back-driving it. A leg
engages a socket's thread when it sits on the socket floor, centred and upright: the current
nut-to-leg pose is written into an inactive weld, which is switched on (so engaging causes no jump),
and the socket floor is removed so the thread can pull the leg down. From then on the leg
descends only by being turned, which a parallel gripper does in twist-release-regrasp cycles.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_korr.envs import pieces


@dataclass(frozen=True)
class EngageTolerance:
    max_height: float = pieces.FLOOR_TOP + 0.0025  # leg bottom above the floor top, tabletop frame
    max_offset: float = 0.0035  # leg axis from socket axis, horizontally
    min_axis_cos: float = 0.98


class ScrewThreads:
    """The threads of one tabletop's sockets, for `n_legs` legs."""

    def __init__(self, model: mujoco.MjModel, tabletop_body: str, n_legs: int, n_sockets: int = 4):
        self.model = model
        self.tabletop = model.body(tabletop_body).id
        self.legs = np.array([model.body(f"leg{i}").id for i in range(n_legs)])
        self.n_sockets = n_sockets
        names = [pieces.socket_names(j) for j in range(n_sockets)]
        self.nuts = np.array([model.body(n.nut_body).id for n in names])
        self.floors = np.array([model.geom(n.floor_geom).id for n in names])
        self.slide_qpos = np.array([model.jnt_qposadr[model.joint(n.slide_joint).id] for n in names])
        self.spin_qpos = np.array([model.jnt_qposadr[model.joint(n.spin_joint).id] for n in names])
        self.welds = np.array(
            [[model.equality(pieces.weld_name(i, j)).id for j in range(n_sockets)] for i in range(n_legs)]
        )
        self.floor_contype = model.geom_contype[self.floors].copy()
        self.tolerance = EngageTolerance()
        self.engaged = np.full(n_legs, -1)  # socket index per leg, -1 if free

    def reset(self, data: mujoco.MjData) -> None:
        data.eq_active[self.welds.ravel()] = 0
        self.model.geom_contype[self.floors] = self.floor_contype
        data.qpos[self.slide_qpos] = 0.0
        data.qpos[self.spin_qpos] = 0.0
        self.engaged[:] = -1

    def leg_bottom_in_tabletop(self, data: mujoco.MjData, leg: int) -> tuple[np.ndarray, np.ndarray]:
        """The leg's bottom centre and axis, in the tabletop frame."""
        r_top = data.xmat[self.tabletop].reshape(3, 3)
        r_leg = data.xmat[self.legs[leg]].reshape(3, 3)
        axis_world = r_leg[:, 2]
        bottom_world = data.xpos[self.legs[leg]] - pieces.LEG_HALF_LENGTH * axis_world
        return r_top.T @ (bottom_world - data.xpos[self.tabletop]), r_top.T @ axis_world

    def update(self, data: mujoco.MjData) -> None:
        """Engage every free leg that now sits in a free socket within tolerance."""
        tol = self.tolerance
        for i in np.flatnonzero(self.engaged < 0):
            bottom, axis = self.leg_bottom_in_tabletop(data, i)
            if bottom[2] > tol.max_height or abs(axis[2]) < tol.min_axis_cos:
                continue
            for j in range(self.n_sockets):
                if j in self.engaged:
                    continue
                # A leg is symmetric end to end, so either end may go in first.
                if np.linalg.norm(bottom[:2] - pieces.SOCKETS[j]) <= tol.max_offset and axis[2] > 0:
                    self._engage(data, i, j)
                    break

    def _engage(self, data: mujoco.MjData, leg: int, socket: int) -> None:
        nut, body = self.nuts[socket], self.legs[leg]
        # The weld holds body2 (leg) at a fixed pose in body1's (nut) frame: store the current one.
        r_nut = data.xmat[nut].reshape(3, 3)
        rel_pos = r_nut.T @ (data.xpos[body] - data.xpos[nut])
        rel_quat = np.zeros(4)
        nut_quat_inv = np.zeros(4)
        mujoco.mju_negQuat(nut_quat_inv, data.xquat[nut])
        mujoco.mju_mulQuat(rel_quat, nut_quat_inv, data.xquat[body])
        eq = self.welds[leg, socket]
        self.model.eq_data[eq, 0:3] = 0.0
        self.model.eq_data[eq, 3:6] = rel_pos
        self.model.eq_data[eq, 6:10] = rel_quat
        self.model.eq_data[eq, 10] = 1.0
        data.eq_active[eq] = 1
        self.model.geom_contype[self.floors[socket]] = 0
        self.engaged[leg] = socket

    def screw_fraction(self, data: mujoco.MjData, socket: int) -> float:
        """How far the socket's nut has turned, 0 (just engaged) to 1 (screwed down).

        Measured on the spin, not the descent: pressing down hard can stretch the soft coupling a little,
        but only turning counts."""
        return float(-data.qpos[self.spin_qpos[socket]] / pieces.THREAD_SPIN)
