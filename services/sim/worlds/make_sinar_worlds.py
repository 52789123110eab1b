#!/usr/bin/env python3
"""Writes the SINAR worlds (e1, e2, e2-moving, e3: MJCF and metadata) into this folder.

The files are committed; this script is how they were made, so that a changed world is made
again rather than edited by hand. Deterministic: it uses its own seeded generator.

    python3 services/sim/worlds/make_sinar_worlds.py

- e1: the events world of the paper's Fig. 3(b): a corridor with a target at each end and a
  blinking obstacle in a gate in the middle; 4 events.
- e2: a maze of 8 x 8 cells of 12.5 cm without loops, one labelled point per cell (64).
- e2-moving: e2 with 11 obstacles driving slowly up and down straight runs of its corridors.
- e3: 7 x 5 cells, 6 of them solid, 29 points, with two identical areas of 2 x 3 cells (the
  same walls, the same ways in and out): a place in one looks like its twin in the other.

Why cells of 12.5 cm (the robot is 4 cm across, its range 30 cm) and mazes without loops: the
paper's protocol scores each third of a run (3 contiguous folds) by a readout trained on the
other two, so every third must hold every point, driven the way the others drive it. The
explorer follows one wall; in a maze without loops that takes it down every corridor, both
ways, and back to the start: a round of 2 x 63 cells. At 12.5 cm a round is 15.75 m, and the
paper's 180,000 iterations (50.4 m) hold 3.2 of them. With cells of 25 cm a round is 31.5 m,
1.6 per run, and a third of the run misses most of what the test third holds (measured: 56 %
test with the paper's settings against 94 % at 12.5 cm). Loops let a wall follower miss
corridors for ever; mazes of identical U-bends (a single winding loop) look the same every few
cells (23 %).

Why e3's twins are two areas and not the whole world: in a world symmetric under a half turn,
without loops, the wall follower's round is symmetric too, so a place and its twin have the
same history all the way back to the centre, and no reservoir can tell them apart (48 %
measured). The paper's E3 has places that look alike ("going from position 27 to 26 looks
identical to the robot as going from position 22 to 24"); here the two areas look alike and
their surroundings do not.
"""
import os
import random

HERE = os.path.dirname(os.path.abspath(__file__))
CELL = 0.125  # m
HALF_T = 0.005  # wall half thickness, m
H = 0.025  # wall half height, m

HEADER = """<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01"/>
  <include file="sinar.xml"/>
  <default>
    <default class="wall">
      <geom type="box" rgba="0.15 0.3 0.8 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="{fx} {fy} 0.01" rgba="0.92 0.92 0.92 1"/>
"""
FOOTER = """  </worldbody>
</mujoco>
"""


def box(name, x, y, hx, hy, cls="wall"):
    return f'    <geom name="{name}" class="{cls}" pos="{x:.4f} {y:.4f} {H}" size="{hx:.4f} {hy:.4f} {H}"/>\n'


class Grid:
    """A grid of cells with walls between them; cell (i, j), i along x, j along y."""

    def __init__(self, nx, ny):
        self.nx, self.ny = nx, ny
        # wall east of (i, j): v[(i, j)]; wall north of (i, j): h[(i, j)]
        self.v = {(i, j): True for i in range(nx - 1) for j in range(ny)}
        self.h = {(i, j): True for i in range(nx) for j in range(ny - 1)}
        self.solid = set()

    def centre(self, i, j):
        return (-self.nx * CELL / 2 + CELL * (i + 0.5), -self.ny * CELL / 2 + CELL * (j + 0.5))

    def open_neighbours(self, i, j):
        out = []
        if i + 1 < self.nx and not self.v[(i, j)]:
            out.append((i + 1, j))
        if i > 0 and not self.v[(i - 1, j)]:
            out.append((i - 1, j))
        if j + 1 < self.ny and not self.h[(i, j)]:
            out.append((i, j + 1))
        if j > 0 and not self.h[(i, j - 1)]:
            out.append((i, j - 1))
        return out

    def walls(self):
        """Wall boxes, collinear neighbours merged: (name, x, y, hx, hy)."""
        out = []
        W, Hh = self.nx * CELL / 2, self.ny * CELL / 2
        # outer walls: inner faces at +-W, +-Hh
        out.append(("wall_n", 0.0, Hh + HALF_T, W + 2 * HALF_T, HALF_T))
        out.append(("wall_s", 0.0, -Hh - HALF_T, W + 2 * HALF_T, HALF_T))
        out.append(("wall_e", W + HALF_T, 0.0, HALF_T, Hh))
        out.append(("wall_w", -W - HALF_T, 0.0, HALF_T, Hh))
        # vertical walls at x between columns i and i+1: runs along j
        for i in range(self.nx - 1):
            x = -W + CELL * (i + 1)
            j = 0
            while j < self.ny:
                if self.v[(i, j)]:
                    k = j
                    while k + 1 < self.ny and self.v[(i, k + 1)]:
                        k += 1
                    y0, y1 = -Hh + CELL * j, -Hh + CELL * (k + 1)
                    out.append((f"wall_v{i}_{j}", x, (y0 + y1) / 2, HALF_T, (y1 - y0) / 2 + HALF_T))
                    j = k + 1
                else:
                    j += 1
        for j in range(self.ny - 1):
            y = -Hh + CELL * (j + 1)
            i = 0
            while i < self.nx:
                if self.h[(i, j)]:
                    k = i
                    while k + 1 < self.nx and self.h[(k + 1, j)]:
                        k += 1
                    x0, x1 = -W + CELL * i, -W + CELL * (k + 1)
                    out.append((f"wall_h{i}_{j}", (x0 + x1) / 2, y, (x1 - x0) / 2 + HALF_T, HALF_T))
                    i = k + 1
                else:
                    i += 1
        # solid cells: a block filling the cell
        for (i, j) in sorted(self.solid):
            x, y = self.centre(i, j)
            out.append((f"block_{i}_{j}", x, y, CELL / 2 - HALF_T, CELL / 2 - HALF_T))
        return out

    def all_walls(self):
        return [("v", k) for k in self.v] + [("h", k) for k in self.h]

    def sides(self, wall):
        kind, (i, j) = wall
        return ((i, j), (i + 1, j)) if kind == "v" else ((i, j), (i, j + 1))

    def set_wall(self, wall, present):
        kind, k = wall
        (self.v if kind == "v" else self.h)[k] = present


def find(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


def maze(grid, rng, extra_openings, pair=lambda w: [w]):
    """Kruskal's maze over the non-solid cells (each removal also removes pair(w)), then
    `extra_openings` more removals for loops."""
    cells = [(i, j) for i in range(grid.nx) for j in range(grid.ny) if (i, j) not in grid.solid]
    parent = {c: c for c in cells}
    walls = grid.all_walls()
    rng.shuffle(walls)
    spare = []
    for w in walls:
        a, b = grid.sides(w)
        if a in grid.solid or b in grid.solid:
            continue
        group = pair(w)
        roots = {find(parent, c) for g in group for c in grid.sides(g)}
        joins = all(find(parent, grid.sides(g)[0]) != find(parent, grid.sides(g)[1]) for g in group)
        if joins and len(roots) >= 2 * len(set(group)):
            for g in group:
                grid.set_wall(g, False)
                x, y = grid.sides(g)
                parent[find(parent, x)] = find(parent, y)
        else:
            spare.append(w)
    # Pairs whose cells were not joinable separately: join whatever is still apart.
    for w in spare:
        a, b = grid.sides(w)
        if find(parent, a) != find(parent, b):
            for g in pair(w):
                grid.set_wall(g, False)
                x, y = grid.sides(g)
                parent[find(parent, x)] = find(parent, y)
    roots = {find(parent, c) for c in cells}
    assert len(roots) == 1, "maze not connected"
    closed = [w for w in grid.all_walls() if (grid.v if w[0] == "v" else grid.h)[w[1]]
              and not any(c in grid.solid for c in grid.sides(w))]
    rng.shuffle(closed)
    opened = 0
    for w in closed:
        if opened >= extra_openings:
            break
        if (grid.v if w[0] == "v" else grid.h)[w[1]]:
            for g in pair(w):
                grid.set_wall(g, False)
            opened += 1


def write(name, xml, toml):
    with open(os.path.join(HERE, f"{name}.xml"), "w") as f:
        f.write(xml)
    with open(os.path.join(HERE, f"{name}.toml"), "w") as f:
        f.write(toml)


def points_toml(grid, names):
    lines = ["point = ["]
    for (i, j), n in names:
        x, y = grid.centre(i, j)
        lines.append(f'  {{ name = "{n}", x = {x:.4f}, y = {y:.4f} }},')
    lines.append("]")
    return "\n".join(lines) + "\n"


def grid_world(name, grid, header_comment, description, extra_xml="", extra_toml=""):
    W, Hh = grid.nx * CELL / 2, grid.ny * CELL / 2
    xml = f"<!-- {name}: {header_comment} Made by make_sinar_worlds.py; see {name}.toml. -->\n"
    xml += HEADER.format(name=name, fx=W + 0.1, fy=Hh + 0.1)
    for (n, x, y, hx, hy) in grid.walls():
        xml += box(n, x, y, hx, hy)
    xml += extra_xml + FOOTER
    cells = [(i, j) for j in range(grid.ny - 1, -1, -1) for i in range(grid.nx) if (i, j) not in grid.solid]
    names = [(c, str(k + 1)) for k, c in enumerate(cells)]
    toml = f"# {name}: {header_comment}\n# Made by make_sinar_worlds.py. Format: README.md in this folder.\n"
    toml += f'name = "{name}"\ndescription = "{description}"\nrobot = "sinar"\nmjcf = "{name}.xml"\n'
    toml += 'start = { point = "1", heading-deg = 0 }\n\n'
    toml += "# One labelled point at the centre of every open cell, numbered row by row from the top left.\n"
    toml += points_toml(grid, names) + extra_toml
    return xml, toml, dict(names)


def braid(grid, rng):
    """Opens one more wall of every dead end (a cell with one way out), so that every corridor
    is part of a loop: a reactive explorer drives through a braid maze rather than into
    pockets it rarely finds."""
    cells = [(i, j) for i in range(grid.nx) for j in range(grid.ny) if (i, j) not in grid.solid]
    for c in cells:
        if len(grid.open_neighbours(*c)) != 1:
            continue
        i, j = c
        options = []
        for w, other in ((("v", (i, j)), (i + 1, j)), (("v", (i - 1, j)), (i - 1, j)),
                         (("h", (i, j)), (i, j + 1)), (("h", (i, j - 1)), (i, j - 1))):
            inside = 0 <= other[0] < grid.nx and 0 <= other[1] < grid.ny and other not in grid.solid
            if inside and (grid.v if w[0] == "v" else grid.h)[w[1]]:
                options.append((len(grid.open_neighbours(*other)) != 1, w))
        options.sort()  # another dead end first: one opening removes two
        if options:
            grid.set_wall(options[0][1], False)


def e2_grid():
    g = Grid(8, 8)
    maze(g, random.Random(2), extra_openings=0)
    return g


def make_e2():
    g = e2_grid()
    xml, toml, _ = grid_world(
        "e2", g,
        "the SINAR localisation maze (the paper's Fig. 6(a)): 8 x 8 cells of 12.5 cm with 11.5 cm corridors and no loops; 64 points.",
        "maze of 8 x 8 cells of 12.5 cm without loops, 64 labelled points")
    write("e2", xml, toml)


def straight_runs(g, length):
    """Straight corridor runs of `length` cells without a wall across: (axis, cells)."""
    runs = []
    for j in range(g.ny):
        for i in range(g.nx - length + 1):
            if all(not g.v[(i + k, j)] for k in range(length - 1)):
                runs.append(("x", [(i + k, j) for k in range(length)]))
    for i in range(g.nx):
        for j in range(g.ny - length + 1):
            if all(not g.h[(i, j + k)] for k in range(length - 1)):
                runs.append(("y", [(i, j + k) for k in range(length)]))
    return runs


MOVER_R = 0.01  # m
# A mover keeps to one side of its corridor, 5 mm from the wall: the robot (on the corridor's
# middle line) passes it with 12.5 mm to spare, swerving as it avoids it. On the middle line it
# would close its corridor, and in a maze without loops that cuts the maze in two (measured: 18
# of 64 points seen). Movers 2.5 cm across left 7.5 mm, and the robot turned back at them more
# often than it passed (69.3 % test, coverage of the thirds 58, 38, 24 points; 2 cm: 81.9 and
# 72.5 % on development seeds 101 and 102).
MOVER_OFFSET = CELL / 2 - HALF_T - MOVER_R - 0.005


def make_e2_moving():
    g = e2_grid()
    rng = random.Random(7)
    runs3, runs2 = straight_runs(g, 3), straight_runs(g, 2)
    rng.shuffle(runs3)
    rng.shuffle(runs2)
    chosen, used = [], set()
    for axis, cells in runs3 + runs2:
        # Not through the start cell, and no cell shared with another run.
        if (0, g.ny - 1) in cells or set(cells) & used:
            continue
        chosen.append((axis, cells))
        used |= set(cells)
        if len(chosen) == 11:
            break
    assert len(chosen) == 11, f"only {len(chosen)} runs"
    extra_xml = "    <!-- moving obstacles: mocap bodies the simulator moves along their paths -->\n"
    extra_toml = "\n# 11 obstacles (cylinders 2 cm across) driving slowly up and down straight corridor runs\n"
    extra_toml += "# of 3 or 2 cells, from the first cell's centre to the last's and back, along one side.\n"
    for k, (axis, cells) in enumerate(chosen):
        side = rng.choice((-1, 1)) * MOVER_OFFSET
        (ax, ay), (bx, by) = g.centre(*cells[0]), g.centre(*cells[-1])
        if axis == "x":
            ay, by = ay + side, by + side
        else:
            ax, bx = ax + side, bx + side
        extra_xml += (f'    <body name="mover{k + 1}" mocap="true" pos="{ax:.4f} {ay:.4f} {H}">\n'
                      f'      <geom type="cylinder" size="{MOVER_R} {H}" rgba="0.1 0.2 0.6 1"/>\n    </body>\n')
        extra_toml += (f'[[obstacle]]\nbody = "mover{k + 1}"\npath = [[{ax:.4f}, {ay:.4f}], [{bx:.4f}, {by:.4f}]]\n'
                       f"speed = 0.005\nback-and-forth = true\n\n")
    xml, toml, _ = grid_world(
        "e2-moving", g,
        "e2 with 11 slowly moving obstacles (the paper's E2 with moving obstacles).",
        "e2 with 11 obstacles moving at 5 mm/s", extra_xml, extra_toml)
    write("e2-moving", xml, toml)


# e3's twin areas: 2 x 3 cells each, the second the first moved 3 cells east.
E3_AREA = [(i, j) for i in (1, 2) for j in (1, 2, 3)]
E3_SHIFT = (3, 0)


def make_e3():
    g = Grid(7, 5)
    area = set(E3_AREA)
    twin = {(i + E3_SHIFT[0], j + E3_SHIFT[1]) for (i, j) in area}
    # One solid cell in each area, at the same place, and four corners and middles of the
    # outer rows, none next to an area (so that the cells round both areas are open alike).
    for c in [(1, 3), (4, 3), (0, 0), (3, 0), (6, 0), (6, 4)]:
        g.solid.add(c)

    def pair(w):
        """A wall in or round an area comes with its twin's: the two areas get the same walls
        and the same ways in and out."""
        kind, (i, j) = w
        a, b = g.sides(w)
        if a in area or b in area:
            return [w, (kind, (i + E3_SHIFT[0], j + E3_SHIFT[1]))]
        if a in twin or b in twin:
            return [(kind, (i - E3_SHIFT[0], j - E3_SHIFT[1])), w]
        return [w]

    maze(g, random.Random(3), extra_openings=0, pair=pair)
    for w in g.all_walls():
        present = [(g.v if x[0] == "v" else g.h)[x[1]] for x in pair(w)]
        assert len(set(present)) == 1, (w, present)
    xml, toml, _ = grid_world(
        "e3", g,
        "the SINAR world with identical areas (the paper's Fig. 6(b)): 7 x 5 cells of 12.5 cm without loops, 6 of them solid, 29 points; two areas of 2 x 3 cells, one 37.5 cm east of the other, have the same walls and the same ways in and out, so that driving through one looks like driving through the other.",
        "7 x 5 cells with two identical areas, 29 labelled points")
    write("e3", xml, toml)


def make_e1():
    L, Wd = 0.5, 0.1  # half length, half width (m): a corridor 1 m x 20 cm
    gate = 0.04  # half width of the gate in the middle, m
    gate_y = 0.04  # its centre: 4 cm north of the corridor's middle line
    xml = ("<!-- e1: the SINAR events world (the paper's Fig. 3(b)): a corridor 1 m x 20 cm with a yellow\n"
           "     target at each end, put back in turn as the robot captures them, a gate 8 cm wide in\n"
           "     the middle, off-centre, that a blinking obstacle closes at random intervals, and a\n"
           "     bump on the north wall before the east end. Made by make_sinar_worlds.py; see e1.toml. -->\n")
    xml += HEADER.format(name="e1", fx=L + 0.1, fy=Wd + 0.1)
    xml += box("wall_n", 0, Wd + HALF_T, L + 2 * HALF_T, HALF_T)
    xml += box("wall_s", 0, -Wd - HALF_T, L + 2 * HALF_T, HALF_T)
    xml += box("wall_e", L + HALF_T, 0, HALF_T, Wd)
    xml += box("wall_w", -L - HALF_T, 0, HALF_T, Wd)
    # The gate is off-centre and the bump on one side: without them the corridor would look the
    # same driven either way, and an event at one end like its twin at the other (each needs a
    # memory of the whole corridor, 18 s, to tell them apart; measured: events 2 and 4 at 8.5 and
    # 16 % test). Now each event has a look of its own.
    north, south = (Wd - gate_y - gate) / 2, (Wd + gate_y - gate) / 2  # stubs' half lengths
    xml += box("gate_n", 0, Wd - north, 0.01, north)
    xml += box("gate_s", 0, -Wd + south, 0.01, south)
    xml += box("bump", 0.3, Wd - 0.02, 0.05, 0.02)
    xml += (f'    <body name="blinker" mocap="true" pos="0 {gate_y:.4f} 0.025">\n'
            f'      <geom type="box" size="0.01 {gate:.4f} {H}" rgba="0.1 0.2 0.6 1"/>\n    </body>\n')
    for side, x in (("east", L - 0.015), ("west", -L + 0.015)):
        xml += (f'    <body name="target_{side}" mocap="true" pos="{x:.4f} 0 0.025">\n'
                f'      <geom type="box" size="0.01 0.04 {H}" rgba="0.95 0.85 0.1 1"/>\n    </body>\n')
    xml += FOOTER
    toml = """# e1: the SINAR events world (the paper's Fig. 3(b)). Made by make_sinar_worlds.py.
# Format: README.md in this folder. The robot drives up and down a corridor 1 m x 20 cm, drawn to
# the target it is after (east first, then west, in turn); a blinking obstacle closes the gate
# in the middle (8 cm wide, 4 cm north of the middle line) at random (exponential) intervals and
# turns it back; a bump 10 cm long on the north wall stands before the east end. The 4 events are places
# passed with a heading, as in the paper's Fig. 3(a).
name = "e1"
description = "corridor with a target at each end and a blinking obstacle in the middle gate, 4 events"
robot = "sinar"
mjcf = "e1.xml"
start = { point = "W", heading-deg = 0 }

point = [
  { name = "W", x = -0.4, y = 0.0 },
  { name = "G", x = -0.075, y = 0.0 },
  { name = "E", x = 0.4, y = 0.0 },
]

[[blinker]]
body = "blinker"
on-mean-s = 20
off-mean-s = 40

[[target]]
body = "target_east"

[[target]]
body = "target_west"

[[event]]
name = "1: through the gate, eastbound"
polygon = [[-0.05, -0.1], [0.05, -0.1], [0.05, 0.1], [-0.05, 0.1]]
heading-deg = 0
tolerance-deg = 60

[[event]]
name = "2: at the east end, eastbound"
polygon = [[0.35, -0.1], [0.475, -0.1], [0.475, 0.1], [0.35, 0.1]]
heading-deg = 0
tolerance-deg = 60

[[event]]
name = "3: through the gate, westbound"
polygon = [[-0.05, -0.1], [0.05, -0.1], [0.05, 0.1], [-0.05, 0.1]]
heading-deg = 180
tolerance-deg = 60

[[event]]
name = "4: at the west end, westbound"
polygon = [[-0.475, -0.1], [-0.35, -0.1], [-0.35, 0.1], [-0.475, 0.1]]
heading-deg = 180
tolerance-deg = 60
"""
    write("e1", xml, toml)


if __name__ == "__main__":
    make_e1()
    make_e2()
    make_e2_moving()
    make_e3()
