"""The lamp's pieces as MJCF: a square base with a threaded socket, a bulb and a hood (shade), after
FurnitureBench's lamp (`furniture_bench/furniture/lamp.py` and `parts/lamp_*.py`), plus the square
table's L-shaped fixture as the scene's obstacle.

Sizes follow FurnitureBench: an 8.4 cm square base (8.47 cm there), a 3.5 cm wide bulb, a hood about
as wide as the base that is gripped by a narrow part on top. Our own choices: the bulb is a capsule
whose bottom end is its screw, and it starts standing on the table, not lying on its side (the
scripted expert and a policy grasp it from above, as one_leg's legs); the hood is an open octagonal
shade with a cap and a knob to grip.

Frames: the base's origin is its centre (it spans z in [-BASE_HALF_HEIGHT, BASE_HALF_HEIGHT]); the
bulb's is its centre; the hood's is the centre of its rim, so a seated hood sits at the base's top
centre. The socket is a round hole (an octagon of boxes) down the base's axis, closed by a floor at
SOCKET_FLOOR_TOP until the bulb engages its thread; the hidden nut carries the thread's slide and spin
joints (see `thread.py`).

The heights are chosen so that a hood can seat only over a screwed-down bulb: screwed down, the bulb's
top is HOOD_CLEARANCE below the hood's cap when the hood's rim rests on the base; a bulb that has not
been screwed stands BULB_THREAD_TRAVEL higher and holds the hood's rim that much above the base.
"""

from __future__ import annotations

import numpy as np

from lerobot_korr.envs.pieces import fixture_xml, octagon_ring
from lerobot_korr.envs.thread import MatingPart, ThreadSite, thread_equalities_xml
from lerobot_korr.envs.world import PieceXML

BASE_HALF = 0.042  # an 8.4 cm square
BASE_HALF_HEIGHT = 0.02
BASE_MASS = 1.5  # heavy, as lamp bases are: with BASE_FRICTION it holds still while the bulb is turned
BASE_FRICTION = 1.0  # its underside on the table (rubber feet)
SOCKET_RADIUS = 0.0195  # inscribed radius of the octagonal hole: 2 mm clearance around the bulb
SOCKET_WALL = 0.005
SOCKET_FLOOR_TOP = -0.006  # the bulb's bottom rests here, in the base frame, until its thread engages

BULB_RADIUS = 0.0175
BULB_HALF_LENGTH = 0.035  # of the capsule's cylinder; the bulb is 2 * (this + BULB_RADIUS) = 10.5 cm long
BULB_END = BULB_HALF_LENGTH + BULB_RADIUS  # centre to either end along the axis
BULB_MASS = 0.08
BULB_THREAD_PITCH = 0.005  # m of descent per full turn
BULB_THREAD_TRAVEL = 0.010  # two full turns to screw the bulb down
BULB_THREAD_SPIN = 2 * np.pi * BULB_THREAD_TRAVEL / BULB_THREAD_PITCH
# Thread friction, as the legs': the arm pressing down as hard as it can (about 250 N, through the pitch's
# lever 0.2 N*m) cannot back-drive it, and a gripped twist turns it well before the base, whose grip on the
# table resists about 0.5 N*m (1.5 kg at friction 1 on the corners of an 8.4 cm square), turns with it.
BULB_THREAD_FRICTION = 0.1

HOOD_INNER = 0.030  # inscribed radius of the shade's octagon: 1.25 cm around the bulb
HOOD_WALL = 0.004
HOOD_CLEARANCE = 0.003
# The screwed-down bulb's top, in the base frame; the hood's rim-to-cap height leaves the clearance above it.
BULB_SCREWED_TOP = SOCKET_FLOOR_TOP - BULB_THREAD_TRAVEL + 2 * BULB_END
HOOD_HEIGHT = BULB_SCREWED_TOP - BASE_HALF_HEIGHT + HOOD_CLEARANCE
HOOD_CAP = 0.004
KNOB_RADIUS = 0.009
KNOB_HALF_HEIGHT = 0.02
HOOD_TOP = HOOD_HEIGHT + HOOD_CAP + 2 * KNOB_HALF_HEIGHT  # rim to the knob's top

BASE_BODY = "lamp_base"
BULB_BODY = "lamp_bulb"
HOOD_BODY = "lamp_hood"
SOCKET_FLOOR = "lamp_socket_floor"

# The base's socket as a thread site: its seat on the floor's top, on the base's axis.
BULB_SITE = ThreadSite(
    "lamp_nut",
    BASE_BODY,
    (0.0, 0.0, SOCKET_FLOOR_TOP),
    floor_geom=SOCKET_FLOOR,
    pitch=BULB_THREAD_PITCH,
    travel=BULB_THREAD_TRAVEL,
    friction=BULB_THREAD_FRICTION,
)
BULB = MatingPart(BULB_BODY, -BULB_END)  # the bulb's bottom end screws in


BASE_LOOK = 'class="shell" rgba="0.30 0.32 0.36 1"'
HOOD_LOOK = 'class="part" rgba="0.80 0.28 0.22 1"'


def _holed_block() -> str:
    """The base as four boxes around a square opening; an octagon ring inside it makes the hole round."""
    s = SOCKET_RADIUS + SOCKET_WALL
    h, hz = BASE_HALF, BASE_HALF_HEIGHT
    boxes = [
        ("front", (-h, h), (-h, -s)),
        ("back", (-h, h), (s, h)),
        ("left", (-h, -s), (-s, s)),
        ("right", (s, h), (-s, s)),
    ]
    geoms = [
        f'<geom name="lamp_base_{name}" {BASE_LOOK} type="box" size="{(x1 - x0) / 2:.5f} {(y1 - y0) / 2:.5f} '
        f'{hz:.5f}" pos="{(x0 + x1) / 2:.5f} {(y0 + y1) / 2:.5f} 0"/>'
        for name, (x0, x1), (y0, y1) in boxes
    ]
    ring = octagon_ring(0.0, 0.0, -hz, hz, SOCKET_RADIUS, SOCKET_WALL, "lamp_socket_hole", BASE_LOOK)
    return "\n".join([*geoms, ring])


def _base() -> str:
    floor_half = (SOCKET_FLOOR_TOP + BASE_HALF_HEIGHT) / 2
    return f"""
<body name="{BASE_BODY}" pos="0.55 0 {BASE_HALF_HEIGHT}">
  <freejoint name="{BASE_BODY}_free"/>
  <inertial pos="0 0 0" mass="{BASE_MASS}"
            diaginertia="{BASE_MASS * (4 * BASE_HALF**2 + 4 * BASE_HALF_HEIGHT**2) / 12:.3e}
                         {BASE_MASS * (4 * BASE_HALF**2 + 4 * BASE_HALF_HEIGHT**2) / 12:.3e}
                         {BASE_MASS * 8 * BASE_HALF**2 / 12:.3e}"/>
  <geom name="lamp_base_support" class="support" type="box" size="{BASE_HALF} {BASE_HALF} 0.002"
        friction="{BASE_FRICTION} 0.005 0.0001"
        pos="0 0 {-BASE_HALF_HEIGHT + 0.002}"/>
  {_holed_block()}
  <geom name="{SOCKET_FLOOR}" class="floor" type="box"
        size="{SOCKET_RADIUS:.5f} {SOCKET_RADIUS:.5f} {floor_half:.5f}"
        pos="0 0 {-BASE_HALF_HEIGHT + floor_half:.5f}"/>
  {BULB_SITE.nut_xml()}
</body>"""


def _bulb() -> str:
    m, r, h = BULB_MASS, BULB_RADIUS, BULB_END
    # A solid capsule's inertia, approximated by a cylinder of the full length.
    ixx = m * (3 * r**2 + (2 * h) ** 2) / 12
    return f"""
<body name="{BULB_BODY}" pos="0.36 -0.22 {BULB_END}">
  <freejoint name="{BULB_BODY}_free"/>
  <inertial pos="0 0 0" mass="{m}" diaginertia="{ixx:.3e} {ixx:.3e} {m * r**2 / 2:.3e}"/>
  <geom name="lamp_bulb_geom" class="part" type="capsule" size="{r} {BULB_HALF_LENGTH}"
        rgba="0.97 0.93 0.70 1"/>
  <geom name="lamp_bulb_screw" type="cylinder" size="{r + 0.0005} 0.012" pos="0 0 {-BULB_HALF_LENGTH + 0.004}"
        contype="0" conaffinity="0" rgba="0.62 0.62 0.66 1"/>
  <geom name="lamp_bulb_mark" type="box" size="0.002 0.005 0.015" pos="{r} 0 0.01" contype="0"
        conaffinity="0" rgba="0.55 0.45 0.20 1"/>
</body>"""


def _hood() -> str:
    outer = HOOD_INNER + HOOD_WALL
    ring = octagon_ring(0.0, 0.0, 0.0, HOOD_HEIGHT, HOOD_INNER, HOOD_WALL, "lamp_hood_wall", HOOD_LOOK)
    knob_z = HOOD_HEIGHT + HOOD_CAP + KNOB_HALF_HEIGHT
    return f"""
<body name="{HOOD_BODY}" pos="0.50 -0.24 0">
  <freejoint name="{HOOD_BODY}_free"/>
  {ring}
  <geom name="lamp_hood_cap" {HOOD_LOOK} type="cylinder" size="{outer / np.cos(np.pi / 8):.5f} {HOOD_CAP / 2}"
        pos="0 0 {HOOD_HEIGHT + HOOD_CAP / 2:.5f}" mass="0.02"/>
  <geom name="lamp_hood_knob" class="part" type="cylinder" size="{KNOB_RADIUS} {KNOB_HALF_HEIGHT}"
        pos="0 0 {knob_z:.5f}" rgba="0.35 0.25 0.20 1" mass="0.01"/>
</body>"""


def lamp_xml() -> PieceXML:
    """The base (socket and thread), the bulb, the hood, and the fixture."""
    return PieceXML(
        bodies=_base() + _bulb() + _hood() + fixture_xml(),
        equalities=thread_equalities_xml((BULB_SITE,), (BULB,)),
    )
