"""The round table's pieces as MJCF: a round tabletop with a threaded hub at its centre, a thick leg
column threaded at both ends, and a round base with a threaded hub (after FurnitureBench's
`round_table`, whose top is about 16 cm across, leg 3.25 cm thick and base 10 cm across).

Assembly happens upside down, as in FurnitureBench: the tabletop lies on its face in the fixture
corner with the hub up, the leg is screwed into the hub by its bottom end, then the base is lowered
hub-up over the leg's top end and screwed onto it.

Tabletop frame: origin at the plate's centre, z up. The hub is an octagonal collar on the plate whose
floor (removed when the leg engages) holds the leg's bottom end at HUB_SEAT, THREAD_TRAVEL above where
it ends up. Leg frame: origin at its centre, z along its axis; its top end carries the base's thread
site (the leg hosts the nut). Base frame: origin at the disc's centre; the hole runs up through the
disc into the hub and is closed by a cap, which holds the leg's top end until the base engages.
"""

from __future__ import annotations

from lerobot_korr.envs.pieces import COLLAR_WALL, fixture_xml, leg_xml, octagon_ring
from lerobot_korr.envs.thread import THREAD_TRAVEL, MatingPart, ThreadSite, thread_equalities_xml
from lerobot_korr.envs.world import PieceXML

TABLETOP_RADIUS = 0.08
PLATE_HALF = 0.01
TABLETOP_MASS = 0.6
# Rubber feet: a round plate wedged in a corner is held against turning only by friction, and the
# thread's own friction (0.2 N*m) must not turn the whole table while the leg is screwed in.
TABLETOP_FOOT_FRICTION = 1.2
LEG_RADIUS = 0.01625
LEG_HALF_LENGTH = 0.05
LEG_MASS = 0.15
HOLE_RADIUS = LEG_RADIUS + 0.002  # 2 mm clearance around the leg, as the square table's sockets
HUB_HEIGHT = 0.02
HUB_SEAT = PLATE_HALF + THREAD_TRAVEL + 0.002  # leg bottom before engaging; ends 2 mm above the plate
BASE_RADIUS = 0.05
BASE_HALF = 0.006  # the disc is 12 mm thick
BASE_HUB_HEIGHT = 0.02
BASE_HUB_WALL = 0.004  # the hub is 4.4 cm across its flats, what FurnitureBench's gripper holds
BASE_CAP = 0.005
BASE_SEAT = BASE_HALF + BASE_HUB_HEIGHT - BASE_CAP  # the cap's underside, in the base frame
BASE_MASS = 0.15

TABLETOP_SITE = ThreadSite("hub_nut", "tabletop", (0.0, 0.0, HUB_SEAT), floor_geom="hub_floor")
LEG_TOP_SITE = ThreadSite("leg_top_nut", "leg", (0.0, 0.0, LEG_HALF_LENGTH), floor_geom="base_cap")
SITES = (TABLETOP_SITE, LEG_TOP_SITE)
PARTS = (
    MatingPart("leg", -LEG_HALF_LENGTH, sites=(TABLETOP_SITE.name,)),
    MatingPart("base", BASE_SEAT, sites=(LEG_TOP_SITE.name,)),
)


def _tabletop() -> str:
    top = PLATE_HALF
    hub = octagon_ring(0.0, 0.0, top, top + HUB_HEIGHT, HOLE_RADIUS, COLLAR_WALL, "hub")
    floor_half = (HUB_SEAT - top) / 2
    return f"""
<body name="tabletop" pos="0.5 0 {PLATE_HALF}">
  <freejoint name="tabletop_free"/>
  <inertial pos="0 0 0" mass="{TABLETOP_MASS}" diaginertia="0.00096 0.00096 0.00192"/>
  <geom name="tabletop_support" class="support" type="cylinder" size="{TABLETOP_RADIUS} 0.002"
        pos="0 0 {-PLATE_HALF + 0.002}" friction="{TABLETOP_FOOT_FRICTION} 0.005 0.0001"/>
  <geom name="tabletop_plate" class="shell" type="cylinder" size="{TABLETOP_RADIUS} {PLATE_HALF}"/>
  {hub}
  <geom name="{TABLETOP_SITE.floor_geom}" class="floor" type="cylinder"
        size="{HOLE_RADIUS - 0.0005:.5f} {floor_half:.5f}" pos="0 0 {top + floor_half:.5f}"/>
  {TABLETOP_SITE.nut_xml()}
</body>"""


def _leg_xml() -> str:
    return leg_xml("leg", "0.35 -0.25", LEG_RADIUS, LEG_HALF_LENGTH, LEG_MASS, inside=LEG_TOP_SITE.nut_xml())


def _base() -> str:
    disc = octagon_ring(
        0.0, 0.0, -BASE_HALF, BASE_HALF, HOLE_RADIUS, BASE_RADIUS - HOLE_RADIUS, "base_disc", 'class="part"'
    )
    hub_top = BASE_HALF + BASE_HUB_HEIGHT
    hub = octagon_ring(0.0, 0.0, BASE_HALF, hub_top, HOLE_RADIUS, BASE_HUB_WALL, "base_hub", 'class="part"')
    return f"""
<body name="base" pos="0.45 -0.3 {BASE_HALF}">
  <freejoint name="base_free"/>
  <inertial pos="0 0 0.003" mass="{BASE_MASS}" diaginertia="1.0e-4 1.0e-4 1.9e-4"/>
  {disc}
  {hub}
  <geom name="{LEG_TOP_SITE.floor_geom}" class="floor" type="cylinder"
        size="{HOLE_RADIUS + BASE_HUB_WALL / 2:.5f} {BASE_CAP / 2:.5f}"
        pos="0 0 {hub_top - BASE_CAP / 2:.5f}"/>
</body>"""


def round_table_xml() -> PieceXML:
    """The tabletop, leg and base, the fixture, and the two threads."""
    return PieceXML(
        bodies=_tabletop() + fixture_xml() + _leg_xml() + _base(),
        equalities=thread_equalities_xml(SITES, PARTS),
    )
