"""Procedural indoor buildings as surface occupancy, and the paper's two test layouts.

``make_world(name_or_seed)`` returns a :class:`~occdiff.sim.world.World`:

- ``"env1"``: a long hallway with classroom cut-outs (recessed door bays) and one right turn (paper, Sec. V,
  Environment 1);
- ``"env2"``: a square of four hallways with four turns around a block of rooms (Environment 2);
- an ``int`` seed: a procedural building, deterministic from the seed.

What a building holds, as a LiDAR map would (surfaces, not solids): floor and ceiling slabs and walls one or
two voxels thick; corridors 1.5-3.5 m wide with ceilings 2.4-3.2 m; classroom-like rooms with open or
closed doors (open doors keep a lintel at 2.0-2.2 m); shallow cut-outs along corridors; L-turns, T- and
4-way intersections, loops; open halls, some with a stairwell (a hole in the floor, descending steps and a
railing); furniture (desks with legs, cabinets and boxes as hollow shells).

Frames: plan cell ``(a, b)`` is lattice column ``(i, j) = (a, b)``; the floor surface is z = 0 (floor voxels
``k in [-t, 0)``), so a robot standing anywhere has its base at z = 0. The world's bounds reach 3.6 m
beyond the outer walls in x, y (a cube cut at any navigable point lies inside them) and from -2.0 m to
1.0 m above the highest ceiling in z. Truth cubes hold UNKNOWN under the floor's surface layer
(:attr:`~occdiff.sim.world.World.hide_under_floor`): whether a slab is one voxel or two is beyond what a
sensor can see, and scoring it made whole-cube IoU depend on the coin the generator tossed for it. They also
hold UNKNOWN at the occupied voxels no sensor inside the building can see
(:attr:`~occdiff.sim.world.World.hide_unobservable`: the far face of a two-voxel outer wall, the core of a
thick wall), so that the truth is the map a LiDAR would make of the whole building from inside it.

``world.meta`` holds what trajectories need: ``"waypoints"`` (ordered ``[x, y]`` metres, a tour of the
corridors with detours through open doors), ``"loop"`` (whether the tour is closed), ``"doors"`` and
``"params"``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from occdiff.shared.errors import DataError
from occdiff.sim.world import ChunkedGrid, World

__all__ = ["GENERATOR_VERSION", "TRUTH_VERSION", "Plan", "env1", "env2", "make_world", "procedural"]

GENERATOR_VERSION = 2
# what a truth cube holds: 1, every occupied voxel of the building (solid walls and slabs, the voxel under the
# floor's surface unknown); 2, the surfaces a sensor inside can see (World.hide_unobservable). The buildings
# themselves (GENERATOR_VERSION, which seeds them) are the same in both.
TRUTH_VERSION = 2
VS = 0.1  # metres per voxel; the generator works in voxel units
MARGIN = 36  # cells of free space kept around the plan: a 6.4 m cube at any navigable point stays inside
K_LO = -20  # lowest lattice layer in bounds (-2.0 m)

Rect = tuple[int, int, int, int]  # (a0, a1, b0, b1) plan cells, half-open


def _m(x: float) -> int:
    """Metres to whole voxels."""
    return int(round(x / VS))


@dataclass
class Plan:
    """A 2D floor plan in voxel units plus the 3D details painted on top of it.

    ``region`` holds the id (1-based) of the corridor / room / hall owning each plan cell, 0 elsewhere.
    """

    width: int
    height: int
    wall: int = 2  # wall thickness in voxels, 1 or 2
    slab: int = 1  # floor and ceiling thickness in voxels, 1 or 2
    region: npt.NDArray[np.int32] = field(init=False)
    ceil: npt.NDArray[np.int16] = field(init=False)
    regions: list[dict[str, Any]] = field(default_factory=list)
    doors: list[dict[str, Any]] = field(default_factory=list)
    boxes: list[tuple[int, int, int, int, int, int]] = field(default_factory=list)
    stairwells: list[Rect] = field(default_factory=list)
    holes: npt.NDArray[np.bool_] = field(init=False)
    blocked: npt.NDArray[np.bool_] = field(init=False)
    lintel: npt.NDArray[np.int16] = field(init=False)

    def __post_init__(self) -> None:
        shape = (self.width, self.height)
        self.region = np.zeros(shape, dtype=np.int32)
        self.ceil = np.zeros(shape, dtype=np.int16)
        self.holes = np.zeros(shape, dtype=bool)
        self.blocked = np.zeros(shape, dtype=bool)
        self.lintel = np.zeros(shape, dtype=np.int16)  # > 0: occupied from this layer up to the ceiling

    # ---- regions --------------------------------------------------------------------------------
    def clip(self, r: Rect) -> Rect:
        return (max(r[0], 0), min(r[1], self.width), max(r[2], 0), min(r[3], self.height))

    def fits(self, r: Rect, gap: int, allow: tuple[int, ...] = ()) -> bool:
        """Whether ``r`` lies in the plan, ``gap`` cells from the edge and from every region not in ``allow``."""
        if r[0] < gap or r[2] < gap or r[1] > self.width - gap or r[3] > self.height - gap or r[1] <= r[0] or r[3] <= r[2]:
            return False
        sub = self.region[r[0] - gap:r[1] + gap, r[2] - gap:r[3] + gap]
        bad = sub != 0
        for a in allow:
            bad &= sub != a
        return not bad.any()

    def add(self, kind: str, r: Rect, ceil_h: float, **info: Any) -> int:
        rid = len(self.regions) + 1
        a0, a1, b0, b1 = self.clip(r)
        sub = self.region[a0:a1, b0:b1]
        new = sub == 0
        sub[new] = rid
        self.ceil[a0:a1, b0:b1][new] = _m(ceil_h)
        self.regions.append({"id": rid, "kind": kind, "rect": (a0, a1, b0, b1), "ceil_h": ceil_h, **info})
        return rid

    def add_door(self, r: Rect, *, open_: bool, top_h: float, inside: tuple[float, float],
                 outside: tuple[float, float], room: int) -> None:
        """A door through the wall cells ``r`` between two regions; ``inside``/``outside`` are metres."""
        a0, a1, b0, b1 = self.clip(r)
        if open_:
            rid = self.add("door", (a0, a1, b0, b1), top_h + 0.3)
            self.regions[rid - 1]["room"] = room
            self.lintel[a0:a1, b0:b1] = _m(top_h)
        self.doors.append({"rect": (a0, a1, b0, b1), "open": open_, "top_h": top_h,
                           "inside": inside, "outside": outside, "room": room})

    # ---- details -----------------------------------------------------------------------------------
    def shell(self, a0: int, a1: int, b0: int, b1: int, k0: int, k1: int) -> None:
        """A hollow box (top and four sides one voxel thick), as a LiDAR sees a cabinet or a crate."""
        self.boxes += [(a0, a1, b0, b1, k1 - 1, k1), (a0, a0 + 1, b0, b1, k0, k1), (a1 - 1, a1, b0, b1, k0, k1),
                       (a0, a1, b0, b0 + 1, k0, k1), (a0, a1, b1 - 1, b1, k0, k1)]
        self.blocked[a0:a1, b0:b1] = True

    def desk(self, a0: int, a1: int, b0: int, b1: int, h: int) -> None:
        """A table: a top slab on four legs; free underneath."""
        self.boxes.append((a0, a1, b0, b1, h - 1, h))
        for la, lb in ((a0, b0), (a1 - 1, b0), (a0, b1 - 1), (a1 - 1, b1 - 1)):
            self.boxes.append((la, la + 1, lb, lb + 1, 0, h - 1))
        self.blocked[a0:a1, b0:b1] = True

    def railing(self, a0: int, a1: int, b0: int, b1: int, h: int = 10) -> None:
        """Posts every ~1 m, a mid rail and a top rail along the strip ``[a0, a1) x [b0, b1)``."""
        self.boxes.append((a0, a1, b0, b1, h - 1, h))
        self.boxes.append((a0, a1, b0, b1, h // 2, h // 2 + 1))
        along_a = (a1 - a0) >= (b1 - b0)
        n = (a1 - a0) if along_a else (b1 - b0)
        for t in list(range(0, n, 10)) + [n - 1]:
            if along_a:
                self.boxes.append((a0 + t, a0 + t + 1, b0, b1, 0, h))
            else:
                self.boxes.append((a0, a1, b0 + t, b0 + t + 1, 0, h))
        self.blocked[a0:a1, b0:b1] = True

    def stairwell(self, r: Rect, along_a: bool, rng: np.random.Generator) -> None:
        """A floor opening with steps descending away from the open end, railed on the other three sides."""
        a0, a1, b0, b1 = r
        self.stairwells.append(r)
        self.holes[a0:a1, b0:b1] = True
        self.blocked[a0 - 2:a1 + 2, b0 - 2:b1 + 2] = True
        tread, rise = 3, 2  # 0.3 m treads, 0.2 m risers (rounded to the lattice)
        n = (a1 - a0) if along_a else (b1 - b0)
        for s in range(n // tread):
            k = -rise * (s + 1)
            lo, hi = s * tread, (s + 1) * tread
            if along_a:
                self.boxes.append((a0 + lo, a0 + hi, b0, b1, k - 1, k))
                self.boxes.append((a0 + lo, a0 + lo + 1, b0, b1, k, k + rise))
            else:
                self.boxes.append((a0, a1, b0 + lo, b0 + hi, k - 1, k))
                self.boxes.append((a0, a1, b0 + lo, b0 + lo + 1, k, k + rise))
        # railings on the two long sides and the far end; the near end (top step) stays open
        if along_a:
            self.railing(a0, a1, b0 - 1, b0, rng.choice([9, 10, 11]))
            self.railing(a0, a1, b1, b1 + 1, 10)
            self.railing(a1, a1 + 1, b0 - 1, b1 + 1, 10)
        else:
            self.railing(a0 - 1, a0, b0, b1, 10)
            self.railing(a1, a1 + 1, b0, b1, 10)
            self.railing(a0 - 1, a1 + 1, b1, b1 + 1, 10)

    # ---- rasterise ------------------------------------------------------------------------------------
    def to_world(self, name: str, meta: dict[str, Any]) -> World:
        free = self.region > 0
        foot = np.ones((2 * self.wall + 1,) * 2, dtype=bool)
        near = ndimage.binary_dilation(free, structure=foot)
        walls = near & ~free
        top = ndimage.grey_dilation(np.where(free, self.ceil, 0).astype(np.int16), footprint=foot)
        k_hi = int(top.max()) + self.slab + 10
        grid = ChunkedGrid((-MARGIN, -MARGIN, K_LO),
                           (self.width + 2 * MARGIN, self.height + 2 * MARGIN, k_hi - K_LO))
        zeros = np.zeros(free.shape, dtype=np.int16)
        # floor under everything the building covers, except stairwell openings
        grid.paint_columns(0, 0, near & ~self.holes, zeros - self.slab, zeros)
        # walls up through the ceiling slab
        grid.paint_columns(0, 0, walls, zeros - self.slab, top + self.slab)
        # ceiling slabs, plus the vertical faces where a lower ceiling meets a higher one
        ceil_top = np.maximum(self.ceil + self.slab, top)
        grid.paint_columns(0, 0, free, self.ceil, ceil_top)
        # lintels over open doors
        has = self.lintel > 0
        grid.paint_columns(0, 0, has, self.lintel, self.ceil)
        for a0, a1, b0, b1, k0, k1 in self.boxes:
            grid.paint_box(a0, a1, b0, b1, k0, k1)
        free_2d = np.zeros((self.width + 2 * MARGIN, self.height + 2 * MARGIN), dtype=bool)
        free_2d[MARGIN:-MARGIN, MARGIN:-MARGIN] = free & ~self.blocked
        meta = {**meta, "doors": self.doors, "regions": [
            {k: v for k, v in r.items() if k in ("id", "kind", "rect", "ceil_h")} for r in self.regions],
            "wall": self.wall, "slab": self.slab, "stairwells": self.stairwells}
        return World.from_grid(name, grid, voxel_size=VS, free_2d=free_2d, floor_z=0.0, meta=meta,
                               hide_under_floor=True, hide_unobservable=True)


# ---- shared building blocks ---------------------------------------------------------------------------

def _centre(r: Rect) -> tuple[float, float]:
    return ((r[0] + r[1]) / 2 * VS, (r[2] + r[3]) / 2 * VS)


def _room_off_corridor(plan: Plan, corr: Rect, side: str, start: int, width: int, depth: int, ceil_h: float,
                       door_w: int, door_open: bool, rng: np.random.Generator, *, furnish: bool = True,
                       recess: int = 0) -> int | None:
    """Place a room on ``side`` (``"a-"``, ``"a+"``, ``"b-"``, ``"b+"``) of corridor ``corr``.

    ``start`` and ``width`` run along the corridor, ``depth`` away from it; the wall between them is
    always 2 cells (an interior wall). With
    ``recess`` > 0 the door sits at the back of a cut-out of that depth, as classroom doors do.
    Returns the room's region id, or None where it does not fit.
    """
    g = 2 + recess
    a0, a1, b0, b1 = corr
    if side in ("b-", "b+"):  # corridor runs along a
        ra0, ra1 = start, start + width
        rb0, rb1 = (b0 - g - depth, b0 - g) if side == "b-" else (b1 + g, b1 + g + depth)
    else:
        rb0, rb1 = start, start + width
        ra0, ra1 = (a0 - g - depth, a0 - g) if side == "a-" else (a1 + g, a1 + g + depth)
    room: Rect = (ra0, ra1, rb0, rb1)
    if not plan.fits(room, 2):
        return None
    # the door: a gap in the wall at a random place along the shared wall, away from the room's corners
    if side in ("b-", "b+"):
        da0 = int(rng.integers(ra0 + 4, max(ra0 + 5, ra1 - 4 - door_w)))
        door_along = (da0, da0 + door_w)
    else:
        db0 = int(rng.integers(rb0 + 4, max(rb0 + 5, rb1 - 4 - door_w)))
        door_along = (db0, db0 + door_w)
    bay: Rect | None = None
    if side == "b-":
        wall_r: Rect = (*door_along, rb1, rb1 + 2)
        if recess:
            bay = (door_along[0] - 4, door_along[1] + 4, rb1 + 2, b0)
    elif side == "b+":
        wall_r = (*door_along, rb0 - 2, rb0)
        if recess:
            bay = (door_along[0] - 4, door_along[1] + 4, b1, rb0 - 2)
    elif side == "a-":
        wall_r = (ra1, ra1 + 2, *door_along)
        if recess:
            bay = (ra1 + 2, a0, door_along[0] - 4, door_along[1] + 4)
    else:
        wall_r = (ra0 - 2, ra0, *door_along)
        if recess:
            bay = (a1, ra0 - 2, door_along[0] - 4, door_along[1] + 4)
    corr_id = int(plan.region[min(max(a0, (a0 + a1) // 2), plan.width - 1), (b0 + b1) // 2])
    if bay is not None and not plan.fits(bay, 2, allow=(corr_id,)):
        return None
    rid = plan.add("room", room, ceil_h)
    if bay is not None:
        plan.add("cutout", bay, plan.regions[corr_id - 1]["ceil_h"] if corr_id else ceil_h)
    dc = _centre(wall_r)
    normal = {"b-": (0.0, -1.0), "b+": (0.0, 1.0), "a-": (-1.0, 0.0), "a+": (1.0, 0.0)}[side]
    reach = 0.6 + (recess + 2) * VS
    plan.add_door(wall_r, open_=door_open, top_h=float(rng.uniform(2.0, 2.2)),
                  inside=(dc[0] + normal[0] * 0.8, dc[1] + normal[1] * 0.8),
                  outside=(dc[0] - normal[0] * reach, dc[1] - normal[1] * reach), room=rid)
    if furnish:
        _furnish(plan, room, wall_r, rng)
    return rid


def _furnish(plan: Plan, room: Rect, door: Rect, rng: np.random.Generator) -> None:
    """Desks in rows (a classroom) or a few cabinets and boxes along the walls, clear of the door."""
    a0, a1, b0, b1 = room
    clear = np.zeros((a1 - a0, b1 - b0), dtype=bool)
    # keep 1.2 m inside the door and a 0.9 m lane from the door to the room centre free
    d0, d1, e0, e1 = door
    clear[max(d0 - 12 - a0, 0):max(d1 + 12 - a0, 0), max(e0 - 12 - b0, 0):max(e1 + 12 - b0, 0)] = True
    ca, cb = (a1 - a0) // 2, (b1 - b0) // 2
    da, db = (d0 + d1) // 2 - a0, (e0 + e1) // 2 - b0
    for t in np.linspace(0.0, 1.0, 40):
        pa, pb = int(da + (ca - da) * t), int(db + (cb - db) * t)
        clear[max(pa - 5, 0):pa + 5, max(pb - 5, 0):pb + 5] = True
    clear[max(ca - 6, 0):ca + 6, max(cb - 6, 0):cb + 6] = True

    def ok(r: Rect) -> bool:
        return (r[0] >= a0 and r[2] >= b0 and r[1] <= a1 and r[3] <= b1
                and not clear[r[0] - a0:r[1] - a0, r[2] - b0:r[3] - b0].any()
                and not plan.blocked[max(r[0] - 3, 0):r[1] + 3, max(r[2] - 3, 0):r[3] + 3].any())

    kind = rng.choice(["classroom", "office", "store"], p=[0.5, 0.3, 0.2])
    if kind == "classroom":
        w, d = int(rng.integers(10, 15)), int(rng.integers(6, 8))
        h = int(rng.integers(7, 8))
        for pa in range(a0 + 8, a1 - w - 6, w + 8):
            for pb in range(b0 + 8, b1 - d - 6, d + 10):
                r = (pa, pa + w, pb, pb + d)
                if ok(r) and rng.random() < 0.85:
                    plan.desk(*r, h)
    n = int(rng.integers(1, 5))
    for _ in range(n * 6):
        if n == 0:
            break
        w, d = int(rng.integers(6, 20)), int(rng.integers(4, 8))
        if rng.random() < 0.5:
            w, d = d, w
        # against a random wall
        wall_side = int(rng.integers(4))
        if wall_side == 0:
            pa, pb = a0 + 1, int(rng.integers(b0 + 1, max(b0 + 2, b1 - d - 1)))
        elif wall_side == 1:
            pa, pb = a1 - w - 1, int(rng.integers(b0 + 1, max(b0 + 2, b1 - d - 1)))
        elif wall_side == 2:
            pa, pb = int(rng.integers(a0 + 1, max(a0 + 2, a1 - w - 1))), b0 + 1
        else:
            pa, pb = int(rng.integers(a0 + 1, max(a0 + 2, a1 - w - 1))), b1 - d - 1
        r = (pa, pa + w, pb, pb + d)
        if ok(r):
            plan.shell(*r, 0, int(rng.integers(5, 20)))
            n -= 1


# ---- the paper's two environments ---------------------------------------------------------------------

def env1() -> World:
    """Environment 1: a ~42 m hallway with classroom cut-outs on both sides and one right turn into a ~16 m
    hallway. Canonical path: from the start of the hallway, around the turn to the end and back."""
    rng = np.random.default_rng(1001)
    plan = Plan(560, 380, wall=2, slab=1)
    w = 26  # 2.6 m hallway
    main: Rect = (10, 450, 250, 250 + w)
    leg: Rect = (450 - w, 450, 80, 250)
    plan.add("corridor", main, 2.7)
    plan.add("corridor", leg, 2.7)
    opens = [True, False, True, True, False, True, False, True, True]
    for n, start in enumerate(range(30, 420, 46)):
        side = "b+" if n % 2 == 0 else "b-"
        if side == "b-" and start > 380:
            continue
        _room_off_corridor(plan, main, side, start, 40, 70 if side == "b+" else 60, 3.0, 10, opens[n % len(opens)],
                           rng, recess=8)
    for n, start in enumerate((100, 160)):
        _room_off_corridor(plan, leg, "a+", start, 50, 60, 2.9, 10, n == 0, rng, recess=8)
    _room_off_corridor(plan, leg, "a-", 120, 60, 80, 2.9, 10, True, rng)
    cy = 250 + w / 2
    pts = [(2.0, cy * VS), ((450 - w / 2) * VS, cy * VS), ((450 - w / 2) * VS, 9.0)]
    meta = {"params": {"layout": "env1", "generator_version": GENERATOR_VERSION}, "loop": False}
    meta["waypoints"] = _with_door_visits(pts, plan, back=True)
    return plan.to_world("env1", meta)


def env2() -> World:
    """Environment 2: a square of four ~22 m hallways with four turns around a block of rooms, rooms and
    cut-outs outside too. Canonical path: one loop around the square."""
    rng = np.random.default_rng(1002)
    plan = Plan(360, 360, wall=2, slab=1)
    w = 24
    lo, hi = 60, 300
    corrs: list[Rect] = [(lo, hi, lo, lo + w), (hi - w, hi, lo, hi), (lo, hi, hi - w, hi), (lo, lo + w, lo, hi)]
    for r in corrs:
        plan.add("corridor", r, 2.8)
    # inner block: rooms facing the hallways
    _room_off_corridor(plan, corrs[0], "b+", lo + w + 4, 90, 80, 2.8, 10, True, rng)
    _room_off_corridor(plan, corrs[2], "b-", lo + w + 100, 90, 80, 2.8, 10, False, rng)
    _room_off_corridor(plan, corrs[1], "a-", lo + w + 100, 80, 70, 2.8, 10, True, rng)
    _room_off_corridor(plan, corrs[3], "a+", lo + w + 4, 80, 70, 2.8, 10, False, rng)
    # outside: classrooms with cut-outs
    for start, side, corr, op in ((80, "b-", 0, True), (180, "b-", 0, False), (90, "a+", 1, True),
                                  (190, "b+", 2, True), (100, "a-", 3, True), (200, "a-", 3, False)):
        _room_off_corridor(plan, corrs[corr], side, start, 60, 45, 3.0, 10, op, rng, recess=6)
    c0, c1 = (lo + w / 2) * VS, (hi - w / 2) * VS
    pts = [(c0 + 4.0, c0), (c1, c0), (c1, c1), (c0, c1), (c0, c0), (c0 + 4.0, c0)]
    meta = {"params": {"layout": "env2", "generator_version": GENERATOR_VERSION}, "loop": True}
    meta["waypoints"] = _with_door_visits(pts, plan, back=False)
    return plan.to_world("env2", meta)


def _with_door_visits(pts: list[tuple[float, float]], plan: Plan, *, back: bool) -> list[list[float]]:
    """Waypoints along the polyline ``pts`` with a visit through every open door the polyline passes."""
    out: list[list[float]] = []
    route = pts + (pts[-2::-1] if back else [])
    doors = [d for d in plan.doors if d["open"]]
    used: set[int] = set()
    for p, q in zip(route[:-1], route[1:], strict=True):
        out.append([p[0], p[1]])
        seg = np.subtract(q, p)
        L = float(np.hypot(*seg))
        if L < 1e-9:
            continue
        u = seg / L
        stops = []
        for n, d in enumerate(doors):
            if n in used:
                continue
            o = np.subtract(d["outside"], p)
            t = float(o @ u)
            off = abs(float(o[0] * u[1] - o[1] * u[0]))
            if 0.0 < t < L and off < 3.0:
                stops.append((t, n, d))
        for t, n, d in sorted(stops, key=lambda s: s[0]):
            used.add(n)
            front = [p[0] + u[0] * t, p[1] + u[1] * t]
            out += [front, list(d["outside"]), list(d["inside"]), _room_centre(plan, d["room"]),
                    list(d["inside"]), list(d["outside"]), front]
    out.append([route[-1][0], route[-1][1]])
    return out


def _room_centre(plan: Plan, rid: int) -> list[float]:
    """The point of room ``rid`` farthest from its walls and furniture (metres)."""
    a0, a1, b0, b1 = plan.regions[rid - 1]["rect"]
    m = (plan.region[a0:a1, b0:b1] == rid) & ~plan.blocked[a0:a1, b0:b1]
    dist = ndimage.distance_transform_edt(m)
    a, b = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return [(a0 + a + 0.5) * VS, (b0 + b + 0.5) * VS]


# ---- procedural buildings ----------------------------------------------------------------------------

def procedural(seed: int) -> World:
    """A building from ``seed``: a corridor graph on a jittered grid (random spanning tree + extra edges
    for loops), halls at some junctions, rooms and cut-outs along the corridors, furniture and stairwells."""
    if not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0:
        raise DataError(f"a world seed is a non-negative int, got {seed!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), GENERATOR_VERSION, 0x5EED]))
    nx, ny = int(rng.integers(2, 4)), int(rng.integers(2, 4))
    if nx * ny < 4 or rng.random() < 0.3:
        nx, ny = max(nx, 2), max(ny, 2)
    xs = np.concatenate([[0], np.cumsum(rng.integers(80, 141, nx - 1))])
    ys = np.concatenate([[0], np.cumsum(rng.integers(80, 141, ny - 1))])
    border = 110  # room for rooms beyond the outermost corridors
    xs, ys = xs + border, ys + border
    plan = Plan(int(xs[-1] + border), int(ys[-1] + border), wall=int(rng.integers(1, 3)),
                slab=int(rng.integers(1, 3)))
    nodes = [(a, b) for a in range(nx) for b in range(ny)]
    cand = [((a, b), (a + 1, b)) for a in range(nx - 1) for b in range(ny)]
    cand += [((a, b), (a, b + 1)) for a in range(nx) for b in range(ny - 1)]
    order = rng.permutation(len(cand))
    parent = {n: n for n in nodes}

    def find(n: tuple[int, int]) -> tuple[int, int]:
        while parent[n] != n:
            n = parent[n]
        return n

    edges = []
    for e in order:
        u, v = cand[e]
        ru, rv = find(u), find(v)
        if ru != rv:
            parent[ru] = rv
            edges.append(cand[e])
        elif rng.random() < 0.35:  # a loop
            edges.append(cand[e])
    degree = {n: 0 for n in nodes}
    for u, v in edges:
        degree[u] += 1
        degree[v] += 1
    widths = {e: int(rng.integers(15, 36)) for e in edges}
    ceils = {e: float(np.round(rng.uniform(2.4, 3.2), 1)) for e in edges}
    halls = {n for n in nodes if degree[n] >= 2 and rng.random() < 0.25}
    pos = {(a, b): (int(xs[a]), int(ys[b])) for a, b in nodes}
    corr_rects: dict[Any, Rect] = {}
    # halls first (they own their junction), then corridors
    for n in sorted(halls):
        ha, hb = int(rng.integers(60, 121)), int(rng.integers(60, 121))
        ca, cb = pos[n]
        r = (ca - ha // 2, ca + ha // 2, cb - hb // 2, cb + hb // 2)
        rid = plan.add("hall", r, float(np.round(rng.uniform(2.9, 3.2), 1)))
        # a stairwell in one quadrant, clear of the 4 m wide lanes where corridors cross the hall
        room_a, room_b = ha // 2 - 20 - 4, hb // 2 - 20 - 4
        if rng.random() < 0.6 and max(room_a, room_b) >= 20 and min(room_a, room_b) >= 11:
            along = room_a >= room_b
            sl = min(int(rng.integers(21, 40)), room_a if along else room_b)
            sw = min(int(rng.integers(11, 19)), room_b if along else room_a)
            la, lb = (sl, sw) if along else (sw, sl)
            a0 = r[0] + 4 if rng.random() < 0.5 else r[1] - 4 - la
            b0 = r[2] + 4 if rng.random() < 0.5 else r[3] - 4 - lb
            plan.stairwell((a0, a0 + la, b0, b0 + lb), along, rng)
        plan.regions[rid - 1]["node"] = n
    for u, v in edges:
        w = widths[(u, v)]
        (ua, ub), (va, vb) = pos[u], pos[v]
        half = w // 2
        # extend to cover the junction square (the widest corridor there decides it)
        ext_u = max(widths[e] for e in edges if u in e) // 2
        ext_v = max(widths[e] for e in edges if v in e) // 2
        if ub == vb:
            r = (min(ua, va) - ext_u, max(ua, va) + ext_v, ub - half, ub - half + w)
        else:
            r = (ua - half, ua - half + w, min(ub, vb) - ext_u, max(ub, vb) + ext_v)
        plan.add("corridor", r, ceils[(u, v)])
        corr_rects[(u, v)] = r
    # rooms (with doors, some behind cut-outs) and plain cut-outs along the corridors
    for (u, v), r in corr_rects.items():
        along_a = pos[u][1] == pos[v][1]
        sides = ("b-", "b+") if along_a else ("a-", "a+")
        lo_s, hi_s = (r[0], r[1]) if along_a else (r[2], r[3])
        for side in sides:
            s = lo_s + int(rng.integers(5, 25))
            while s < hi_s - 30:
                width = int(rng.integers(30, 80))
                if rng.random() < 0.2:  # a plain cut-out: an alcove open to the corridor
                    depth = int(rng.integers(6, 16))
                    cw = int(rng.integers(15, 30))
                    cut = _side_rect(r, side, s, cw, depth, 0)
                    cid = int(plan.region[(r[0] + r[1]) // 2, (r[2] + r[3]) // 2])
                    if plan.fits(cut, 2, allow=(cid,)):
                        plan.add("cutout", cut, ceils[(u, v)])
                    s += cw + int(rng.integers(10, 30))
                    continue
                if rng.random() < 0.75:
                    depth = int(rng.integers(35, 81))
                    recess = int(rng.integers(5, 12)) if rng.random() < 0.35 else 0
                    ok = _room_off_corridor(plan, r, side, s, width, depth, float(np.round(rng.uniform(2.4, 3.2), 1)),
                                            int(rng.integers(9, 17)), bool(rng.random() < 0.65), rng, recess=recess)
                    if ok is not None:
                        s += width + 2
                        continue
                s += int(rng.integers(10, 30))
    # boxes in halls
    for reg in list(plan.regions):
        if reg["kind"] != "hall":
            continue
        a0, a1, b0, b1 = reg["rect"]
        for _ in range(int(rng.integers(0, 4))):
            w, d = int(rng.integers(5, 15)), int(rng.integers(5, 15))
            pa = int(rng.integers(a0 + 2, a1 - w - 2))
            pb = int(rng.integers(b0 + 2, b1 - d - 2))
            ca, cb = (a0 + a1) // 2, (b0 + b1) // 2
            if (pa < ca + 22 and pa + w > ca - 22) or (pb < cb + 22 and pb + d > cb - 22):
                continue  # keep the crossing lanes clear
            if not plan.blocked[pa - 3:pa + w + 3, pb - 3:pb + d + 3].any():
                plan.shell(pa, pa + w, pb, pb + d, 0, int(rng.integers(4, 12)))
    # the tour: depth-first over the corridor graph from a random node, back along tree edges
    adj: dict[tuple[int, int], list[tuple[int, int]]] = {n: [] for n in nodes}
    for u, v in edges:
        adj[u].append(v)
        adj[v].append(u)
    start = nodes[int(rng.integers(len(nodes)))]
    route: list[tuple[int, int]] = [start]
    seen_e: set[frozenset[tuple[int, int]]] = set()

    def walk(n: tuple[int, int]) -> None:
        for m in sorted(adj[n], key=lambda _: rng.random()):
            e = frozenset((n, m))
            if e in seen_e:
                continue
            seen_e.add(e)
            route.append(m)
            walk(m)
            route.append(n)

    walk(start)
    pts = [(pos[n][0] * VS, pos[n][1] * VS) for n in route]
    params = {"seed": int(seed), "generator_version": GENERATOR_VERSION, "grid": [nx, ny],
              "edges": len(edges), "halls": len(halls)}
    meta = {"params": params, "loop": False, "waypoints": _with_door_visits(pts, plan, back=False)}
    return plan.to_world(f"proc-{int(seed)}", meta)


def _side_rect(r: Rect, side: str, start: int, width: int, depth: int, gap: int) -> Rect:
    a0, a1, b0, b1 = r
    if side == "b-":
        return (start, start + width, b0 - gap - depth, b0 - gap)
    if side == "b+":
        return (start, start + width, b1 + gap, b1 + gap + depth)
    if side == "a-":
        return (a0 - gap - depth, a0 - gap, start, start + width)
    return (a1 + gap, a1 + gap + depth, start, start + width)


def make_world(name_or_seed: str | int) -> World:
    """``"env1"``, ``"env2"``, or a procedural building from an int seed (a numeric string works too)."""
    if isinstance(name_or_seed, str):
        key = name_or_seed.strip().lower()
        if key == "env1":
            return env1()
        if key == "env2":
            return env2()
        if key.lstrip("-").isdigit():
            return procedural(int(key))
        raise DataError(f"unknown world {name_or_seed!r}: use 'env1', 'env2' or an int seed")
    if isinstance(name_or_seed, bool) or not isinstance(name_or_seed, int | np.integer):
        raise DataError(f"a world is 'env1', 'env2' or an int seed, got {name_or_seed!r}")
    return procedural(int(name_or_seed))

