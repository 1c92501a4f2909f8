"""Furniture pieces as MJCF: the square table (a tabletop with four threaded corner sockets, four
legs) and the corner fixture the tabletop is pushed against.

Tabletop frame: origin at the plate's centre, z up. The plate spans z in [-PLATE_HALF, PLATE_HALF];
socket collars rise above it. A socket is a round hole (an octagon of boxes) through the plate and
collar, closed below by a floor at FLOOR_TOP. Each socket is a thread site (`thread.py`) whose seat
is the floor's top: a hidden nut with coupled slide and spin joints, and an inactive weld to each leg.
The fixture is shared by every task (`fixture_xml`); the octagon ring makes any round hole.
"""

from __future__ import annotations

import numpy as np

from lerobot_korr.envs.thread import MatingPart, ThreadSite, thread_equalities_xml
from lerobot_korr.envs.world import PieceXML

TABLETOP_HALF = 0.08  # a 16 cm square
PLATE_HALF = 0.01  # 2 cm thick
SOCKET_OFFSET = 0.052  # socket axes at (+-, +-) this from the centre
HOLE_RADIUS = 0.0145  # inscribed radius of the octagonal hole: 2 mm clearance around a leg
COLLAR_WALL = 0.005
COLLAR_HEIGHT = 0.02
FLOOR_TOP = 0.005  # a leg rests here, in the tabletop frame, until its thread engages
LEG_RADIUS = 0.0125
LEG_HALF_LENGTH = 0.05
LEG_MASS = 0.1
TABLETOP_MASS = 0.4
N_LEGS = 4
FIXTURE_HEIGHT = 0.035
FIXTURE_THICKNESS = 0.02
FIXTURE_LENGTH = 0.26

SOCKETS = np.array(
    [[SOCKET_OFFSET, SOCKET_OFFSET], [-SOCKET_OFFSET, SOCKET_OFFSET], [-SOCKET_OFFSET, -SOCKET_OFFSET],
     [SOCKET_OFFSET, -SOCKET_OFFSET]]
)  # fmt: skip


# One thread site per socket, its seat on the floor's top; any leg fits any socket by its bottom end.
SOCKET_SITES = tuple(
    ThreadSite(f"nut{j}", "tabletop", (float(x), float(y), FLOOR_TOP), floor_geom=f"socket{j}_floor")
    for j, (x, y) in enumerate(SOCKETS)
)
LEGS = tuple(MatingPart(f"leg{i}", -LEG_HALF_LENGTH) for i in range(N_LEGS))


def octagon_ring(
    cx: float,
    cy: float,
    z0: float,
    z1: float,
    inner: float,
    wall: float,
    prefix: str,
    attrs: str = 'class="shell"',
) -> str:
    """Eight boxes whose inner faces are tangent to a circle of radius `inner`; `attrs` are the geoms'
    class and any other attributes."""
    half_side = inner * np.tan(np.pi / 8) + wall * np.tan(np.pi / 8)
    r = inner + wall / 2
    zc, hz = (z0 + z1) / 2, (z1 - z0) / 2
    geoms = []
    for k in range(8):
        a = k * np.pi / 4
        geoms.append(
            f'<geom name="{prefix}_{k}" {attrs} type="box" '
            f'size="{wall / 2:.5f} {half_side:.5f} {hz:.5f}" '
            f'pos="{cx + r * np.cos(a):.5f} {cy + r * np.sin(a):.5f} {zc:.5f}" euler="0 0 {a:.5f}"/>'
        )
    return "\n".join(geoms)


def cylinder_inertial(mass: float, radius: float, half_length: float) -> str:
    """A solid cylinder's `<inertial>` about its centre, axis z."""
    side = mass * (3 * radius**2 + (2 * half_length) ** 2) / 12
    axial = mass * radius**2 / 2
    return f'<inertial pos="0 0 0" mass="{mass}" diaginertia="{side:.3e} {side:.3e} {axial:.3e}"/>'


def leg_xml(name: str, xy: str, radius: float, half_length: float, mass: float, inside: str = "") -> str:
    """A free-standing leg: a cylinder along its z with a dark stripe that shows its turning, standing at
    `xy` (reset moves it); `inside` adds child MJCF (a thread site's nut)."""
    return f"""
<body name="{name}" pos="{xy} {half_length}">
  <freejoint name="{name}_free"/>
  {cylinder_inertial(mass, radius, half_length)}
  <geom name="{name}_geom" class="part" type="cylinder" size="{radius} {half_length}"
        rgba="0.80 0.62 0.40 1"/>
  <geom name="{name}_mark" type="box" size="0.002 0.006 0.03" pos="{radius} 0 0.01" contype="0"
        conaffinity="0" rgba="0.35 0.25 0.15 1"/>{inside}
</body>"""


def _holed_plate() -> str:
    """The plate as boxes around four square openings; octagon rings inside them make the holes round."""
    h = TABLETOP_HALF
    # A square opening large enough for the octagon's outer boxes to fill its rim.
    s = HOLE_RADIUS + COLLAR_WALL
    lo, hi = SOCKET_OFFSET - s, SOCKET_OFFSET + s
    boxes = []

    def box(x0: float, x1: float, y0: float, y1: float, name: str) -> None:
        boxes.append(
            f'<geom name="{name}" class="shell" type="box" '
            f'size="{(x1 - x0) / 2:.5f} {(y1 - y0) / 2:.5f} {PLATE_HALF:.5f}" '
            f'pos="{(x0 + x1) / 2:.5f} {(y0 + y1) / 2:.5f} 0"/>'
        )

    box(-h, h, -lo, lo, "plate_mid")
    for sign, tag in ((1, "p"), (-1, "n")):
        ya, yb = sorted((sign * lo, sign * hi))
        box(-lo, lo, ya, yb, f"plate_{tag}_between")
        box(hi, h, ya, yb, f"plate_{tag}_right")
        box(-h, -hi, ya, yb, f"plate_{tag}_left")
        yc, yd = sorted((sign * hi, sign * h))
        box(-h, h, yc, yd, f"plate_{tag}_edge")
    return "\n".join(boxes)


def _socket(j: int) -> str:
    cx, cy = SOCKETS[j]
    site = SOCKET_SITES[j]
    in_plate = octagon_ring(cx, cy, -PLATE_HALF, PLATE_HALF, HOLE_RADIUS, COLLAR_WALL, f"socket{j}_hole")
    collar = octagon_ring(
        cx, cy, PLATE_HALF, PLATE_HALF + COLLAR_HEIGHT, HOLE_RADIUS, COLLAR_WALL, f"socket{j}_collar"
    )
    floor_half = (FLOOR_TOP + PLATE_HALF) / 2
    return f"""
{in_plate}
{collar}
<geom name="{site.floor_geom}" class="floor" type="box"
      size="{HOLE_RADIUS:.5f} {HOLE_RADIUS:.5f} {floor_half:.5f}"
      pos="{cx:.5f} {cy:.5f} {-PLATE_HALF + floor_half:.5f}"/>{site.nut_xml()}"""


def fixture_xml() -> str:
    """The L-shaped fixture, a mocap body placed at reset. Its frame is its inner corner; the walls lie
    behind (+x) and to the left (+y) of it."""
    half_len = FIXTURE_LENGTH / 2
    t = FIXTURE_THICKNESS / 2
    fh = FIXTURE_HEIGHT / 2
    return f"""
<body name="fixture" mocap="true" pos="0.65 0.12 0">
  <geom name="fixture_back" class="fixture" type="box" size="{t} {half_len} {fh}"
        pos="{t} {-half_len + 2 * t} {fh}"/>
  <geom name="fixture_side" class="fixture" type="box" size="{half_len} {t} {fh}"
        pos="{-half_len + 2 * t} {t} {fh}"/>
</body>"""


def square_table_xml() -> PieceXML:
    """Tabletop with four sockets, four legs, and the fixture."""
    sockets = "\n".join(_socket(j) for j in range(4))
    legs = "\n".join(
        leg_xml(f"leg{i}", f"{0.3 + 0.08 * i:.3f} -0.25", LEG_RADIUS, LEG_HALF_LENGTH, LEG_MASS)
        for i in range(N_LEGS)
    )
    tabletop = f"""
<body name="tabletop" pos="0.5 0 {PLATE_HALF}">
  <freejoint name="tabletop_free"/>
  <inertial pos="0 0 0" mass="{TABLETOP_MASS}" diaginertia="0.0017 0.0017 0.0034"/>
  <geom name="tabletop_support" class="support" type="box" size="{TABLETOP_HALF} {TABLETOP_HALF} 0.002"
        pos="0 0 {-PLATE_HALF + 0.002}"/>
  {_holed_plate()}
  {sockets}
</body>"""
    return PieceXML(
        bodies=tabletop + fixture_xml() + legs, equalities=thread_equalities_xml(SOCKET_SITES, LEGS)
    )
