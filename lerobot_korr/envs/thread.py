"""Screw threads that take real turning.

A thread is a *site* on a host body (a tabletop socket, a leg's end, a lamp base's socket) and the
*mating parts* that can screw onto it. Each site carries a hidden nut body with a slide and a spin
joint on the site axis, coupled by `slide = pitch / 2pi * spin`, so it descends only while it turns;
friction on the spin keeps a push from back-driving it. A part engages a site when its mating end
sits on the seat, centred and aligned with the axis: the current nut-to-part pose is written into an
inactive weld, which is switched on (so engaging causes no jump), and the site's floor, if it has
one, is removed so the thread can draw the part in. From then on the part moves along the axis only
by being turned, which a parallel gripper does in twist-release-regrasp cycles.

Site frame: origin at the seat (where the mating end rests before it engages), z along the site axis,
pointing the way a part comes in from; screwing moves the mating end `travel` along -z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

THREAD_PITCH = 0.005  # m of travel per full turn
THREAD_TRAVEL = 0.005  # one full turn to screw a part down
# Thread friction: high enough that pressing down (through the pitch's lever) cannot back-drive the nut
# below ~250 N, low enough that a gripped twist turns it easily.
THREAD_FRICTION = 0.2
# `ScrewThreads.progress`: the distance over which a free part's score falls by e. The committed base's
# failures stop a leg 30-45 mm from a socket (docs/base_policy.md, "Where it fails"), where this still
# changes by ~1 % of its range a millimetre.
PROGRESS_LENGTH = 0.03
# Both equalities (and the spin's friction) as stiff as MuJoCo allows at this timestep: at the default
# softness a part's weight pulls the slide down freely, and at impedance 0.99 a 50 N push without a
# turn still stretched the coupling and the weld by 1.1 mm (a fifth of the travel); at 0.9999 (MuJoCo's
# maximum) by 0.08 mm.
EQUALITY_SOFTNESS = 'solref="0.004 1" solimp="0.9999 0.9999 0.001"'
FRICTION_SOFTNESS = 'solreffriction="0.004 1" solimpfriction="0.9999 0.9999 0.001"'
# The ends of the thread as stiff: at the default softness a 0.5 N*m twist turned it 0.35 rad past its stop.
LIMIT_SOFTNESS = 'solreflimit="0.004 1" solimplimit="0.9999 0.9999 0.001"'


@dataclass(frozen=True)
class EngageTolerance:
    max_height: float = 0.0025  # mating end above the seat, along the site axis
    max_offset: float = 0.0035  # mating end from the site axis, across it
    min_axis_cos: float = 0.98  # the part's z against the site axis


@dataclass(frozen=True)
class ThreadSite:
    """A threaded seat on `host`: position and axis in the host frame, and the nut's names."""

    name: str  # the nut body; its joints are `{name}_slide` and `{name}_spin`
    host: str
    pos: tuple[float, float, float]
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    floor_geom: str | None = None  # what a part rests on until it engages; removed on engagement
    pitch: float = THREAD_PITCH
    travel: float = THREAD_TRAVEL
    friction: float = THREAD_FRICTION  # N*m on the spin: what a twist must overcome, and a push cannot
    tolerance: EngageTolerance = field(default_factory=EngageTolerance)

    @property
    def slide_joint(self) -> str:
        return f"{self.name}_slide"

    @property
    def spin_joint(self) -> str:
        return f"{self.name}_spin"

    @property
    def spin(self) -> float:
        """rad of turning from engaged to screwed down."""
        return 2 * np.pi * self.travel / self.pitch

    def nut_xml(self) -> str:
        """The nut, to be placed inside the host body's MJCF. It has no collision geometry, only the
        thread's joints. Its small armature keeps the weld stiff against a part's weight; frictionloss
        keeps the thread from being back-driven by a push."""
        x, y, z = self.pos
        frame = (
            "" if tuple(self.axis) == (0.0, 0.0, 1.0) else ' zaxis="{:.6f} {:.6f} {:.6f}"'.format(*self.axis)
        )
        return f"""
<body name="{self.name}" pos="{x:.5f} {y:.5f} {z:.5f}"{frame}>
  <inertial pos="0 0 0" mass="0.02" diaginertia="1e-5 1e-5 1e-5"/>
  <joint name="{self.slide_joint}" type="slide" axis="0 0 1" range="{-self.travel:.5f} 0" armature="0.05"
         damping="0.5" {LIMIT_SOFTNESS}/>
  <joint name="{self.spin_joint}" type="hinge" axis="0 0 1" range="{-self.spin:.5f} 0" armature="0.001"
         frictionloss="{self.friction}" damping="0.002"
         {FRICTION_SOFTNESS} {LIMIT_SOFTNESS}/>
</body>"""


@dataclass(frozen=True)
class MatingPart:
    """A part that screws onto thread sites: its body, where its mating end lies along the body's z
    (e.g. minus a leg's half length: the bottom end), and the sites it fits (None: all)."""

    body: str
    end: float
    sites: tuple[str, ...] | None = None

    def fits(self, site: ThreadSite) -> bool:
        return self.sites is None or site.name in self.sites


def weld_name(part: MatingPart, site: ThreadSite) -> str:
    return f"thread_{part.body}_{site.name}"


def thread_equalities_xml(sites: tuple[ThreadSite, ...], parts: tuple[MatingPart, ...]) -> str:
    """Each site's slide-spin coupling, then an inactive weld per fitting (part, site) pair."""
    couplings = [
        f'<joint joint1="{s.slide_joint}" joint2="{s.spin_joint}" '
        f'polycoef="0 {s.pitch / (2 * np.pi):.7f} 0 0 0" {EQUALITY_SOFTNESS}/>'
        for s in sites
    ]
    welds = [
        f'<weld name="{weld_name(p, s)}" body1="{s.name}" body2="{p.body}" active="false" '
        f"{EQUALITY_SOFTNESS}/>"
        for p in parts
        for s in sites
        if p.fits(s)
    ]
    return "\n".join(couplings + welds)


class ScrewThreads:
    """The threads of a set of sites and the parts that mate with them, in a compiled model."""

    def __init__(self, model: mujoco.MjModel, sites: tuple[ThreadSite, ...], parts: tuple[MatingPart, ...]):
        self.model = model
        self.sites, self.parts = tuple(sites), tuple(parts)
        self.hosts = np.array([model.body(s.host).id for s in sites])
        self.site_pos = np.array([s.pos for s in sites], dtype=float)
        self.site_rot = np.array([_frame_from_axis(s.axis) for s in sites])
        self.bodies = np.array([model.body(p.body).id for p in parts])
        self.nuts = np.array([model.body(s.name).id for s in sites])
        self.slide_qpos = np.array([model.jnt_qposadr[model.joint(s.slide_joint).id] for s in sites])
        self.spin_qpos = np.array([model.jnt_qposadr[model.joint(s.spin_joint).id] for s in sites])
        self.spin = np.array([s.spin for s in sites])
        # welds[i, j]: part i on site j, -1 where the part does not fit the site.
        self.welds = np.array(
            [[model.equality(weld_name(p, s)).id if p.fits(s) else -1 for s in sites] for p in parts]
        )
        self.floors = {j: model.geom(s.floor_geom).id for j, s in enumerate(sites) if s.floor_geom}
        self.floor_contype = {j: int(model.geom_contype[g]) for j, g in self.floors.items()}
        self.engaged = np.full(len(parts), -1)  # site index per part, -1 if free

    def reset(self, data: mujoco.MjData) -> None:
        data.eq_active[self.welds[self.welds >= 0]] = 0
        for j, geom in self.floors.items():
            self.model.geom_contype[geom] = self.floor_contype[j]
        data.qpos[self.slide_qpos] = 0.0
        data.qpos[self.spin_qpos] = 0.0
        self.engaged[:] = -1

    def end_in_site(self, data: mujoco.MjData, part: int, site: int) -> tuple[np.ndarray, np.ndarray]:
        """The part's mating end and z axis in the site's rest frame (the seat; it moves with the host,
        not with the nut)."""
        host = self.hosts[site]
        r_host = data.xmat[host].reshape(3, 3)
        r_part = data.xmat[self.bodies[part]].reshape(3, 3)
        axis_world = r_part[:, 2]
        end_world = data.xpos[self.bodies[part]] + self.parts[part].end * axis_world
        end_host = r_host.T @ (end_world - data.xpos[host]) - self.site_pos[site]
        rot = self.site_rot[site]
        return rot.T @ end_host, rot.T @ (r_host.T @ axis_world)

    def update(self, data: mujoco.MjData) -> None:
        """Engage every free part whose mating end now sits on a free site it fits, within tolerance."""
        for i in np.flatnonzero(self.engaged < 0):
            for j, site in enumerate(self.sites):
                if self.welds[i, j] < 0 or j in self.engaged:
                    continue
                end, axis = self.end_in_site(data, i, j)
                tol = site.tolerance
                if end[2] > tol.max_height or axis[2] < tol.min_axis_cos:
                    continue
                if np.linalg.norm(end[:2]) <= tol.max_offset:
                    self._engage(data, i, j)
                    break

    def _engage(self, data: mujoco.MjData, part: int, site: int) -> None:
        nut, body = self.nuts[site], self.bodies[part]
        # The weld holds body2 (part) at a fixed pose in body1's (nut) frame: store the current one.
        r_nut = data.xmat[nut].reshape(3, 3)
        rel_pos = r_nut.T @ (data.xpos[body] - data.xpos[nut])
        rel_quat = np.zeros(4)
        nut_quat_inv = np.zeros(4)
        mujoco.mju_negQuat(nut_quat_inv, data.xquat[nut])
        mujoco.mju_mulQuat(rel_quat, nut_quat_inv, data.xquat[body])
        eq = self.welds[part, site]
        self.model.eq_data[eq, 0:3] = 0.0
        self.model.eq_data[eq, 3:6] = rel_pos
        self.model.eq_data[eq, 6:10] = rel_quat
        self.model.eq_data[eq, 10] = 1.0
        data.eq_active[eq] = 1
        if site in self.floors:
            self.model.geom_contype[self.floors[site]] = 0
        self.engaged[part] = site

    def progress(self, data: mujoco.MjData, assemblies: int = 1, length: float = PROGRESS_LENGTH) -> float:
        """How far the `assemblies` furthest parts have got, in [0, 1] (their mean): a free part scores
        0.5 * exp(-d / length), d its mating end's distance to the seat of the nearest free site it fits; an
        engaged part 0.5 + 0.5 * its screw fraction. The env's `reward_shaping` rewards its increase."""
        per_part = np.zeros(len(self.parts))
        for i in range(len(self.parts)):
            site = int(self.engaged[i])
            if site >= 0:
                per_part[i] = 0.5 + 0.5 * min(max(self.screw_fraction(data, site), 0.0), 1.0)
                continue
            for j in range(len(self.sites)):
                if self.welds[i, j] < 0 or j in self.engaged:
                    continue
                end, _ = self.end_in_site(data, i, j)
                # Below the seat counts as at it: a part pushed past it (before it engages) is not further.
                distance = math.hypot(float(np.linalg.norm(end[:2])), max(float(end[2]), 0.0))
                per_part[i] = max(per_part[i], 0.5 * math.exp(-distance / length))
        return float(np.sort(per_part)[::-1][:assemblies].mean())

    def screw_fraction(self, data: mujoco.MjData, site: int) -> float:
        """How far the site's nut has turned, 0 (just engaged) to 1 (screwed down).

        Measured on the spin, not the descent: pressing down hard can stretch the soft coupling a little,
        but only turning counts."""
        return float(-data.qpos[self.spin_qpos[site]] / self.spin[site])

    def screwed_down(
        self, data: mujoco.MjData, part: int, fraction: float, tol: np.ndarray, min_axis_cos: float
    ) -> bool:
        """Whether an engaged part is turned at least `fraction` and its mating end lies within `tol`
        (per axis, site frame) of the screwed-down pose, its axis within `min_axis_cos` of the site's."""
        site = int(self.engaged[part])
        if site < 0 or self.screw_fraction(data, site) < fraction:
            return False
        end, axis = self.end_in_site(data, part, site)
        target = np.array([0.0, 0.0, -self.sites[site].travel])
        return bool(np.all(np.abs(end - target) <= tol) and axis[2] >= min_axis_cos)


def _frame_from_axis(axis) -> np.ndarray:
    """A rotation whose z is `axis` (x and y as MuJoCo's zaxis attribute picks them; identity for +z)."""
    z = np.asarray(axis, dtype=float)
    z = z / np.linalg.norm(z)
    quat = np.zeros(4)
    mujoco.mju_quatZ2Vec(quat, z)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)
