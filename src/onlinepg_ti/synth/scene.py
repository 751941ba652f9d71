"""Procedural indoor scenes: rooms of walls/floor/ceiling (stuff) and ScanNet-20 furniture (things).

A scene is a flat list of analytic primitives (boxes, vertical cylinders, planes), each owned by an
instance; an instance has a class, a material and a list of instances it touches (for the
under-segmentation noise of the 2D priors). World frame: z up, metres, floor at z = 0.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from ..labels import STUFF_CLASSES
from .render import BOX, CYLINDER, PLANE

# The benchmark's label set (= labels.json): ScanNet-20 plus ceiling (as Replica evaluates it).
CLASSES = ["wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
           "picture", "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink",
           "bathtub", "otherfurniture", "ceiling"]
# Words in the vocabulary that are not in the scenes: open-vocabulary distractors.
EXTRA_VOCABULARY = ["lamp", "plant", "rug", "monitor"]
CLASS_ID = {n: i for i, n in enumerate(CLASSES)}
ROOM_HEIGHT = 2.7
WALL_T = 0.1  # wall thickness

# Class -> (albedo palette, texture pattern): 0 paint, 1 wood, 2 tiles, 3 fabric.
MATERIALS = {
    "wall": ([(0.85, 0.83, 0.78), (0.78, 0.82, 0.85), (0.86, 0.80, 0.72)], 0),
    "floor": ([(0.55, 0.42, 0.30), (0.62, 0.60, 0.58)], 2),
    "ceiling": ([(0.93, 0.93, 0.92)], 0),
    "cabinet": ([(0.55, 0.38, 0.22), (0.9, 0.9, 0.88)], 1),
    "bed": ([(0.35, 0.45, 0.65), (0.8, 0.75, 0.7)], 3),
    "chair": ([(0.25, 0.2, 0.18), (0.6, 0.15, 0.12), (0.2, 0.35, 0.55)], 1),
    "sofa": ([(0.45, 0.3, 0.55), (0.3, 0.45, 0.35), (0.5, 0.5, 0.52)], 3),
    "table": ([(0.62, 0.45, 0.28), (0.4, 0.28, 0.18)], 1),
    "door": ([(0.7, 0.55, 0.38), (0.92, 0.92, 0.9)], 1),
    "window": ([(0.55, 0.7, 0.85)], 0),
    "bookshelf": ([(0.45, 0.3, 0.18), (0.3, 0.2, 0.12)], 1),
    "picture": ([(0.8, 0.3, 0.2), (0.2, 0.5, 0.3), (0.9, 0.75, 0.2)], 3),
    "counter": ([(0.35, 0.35, 0.38), (0.85, 0.85, 0.82)], 2),
    "desk": ([(0.7, 0.6, 0.45), (0.3, 0.3, 0.3)], 1),
    "curtain": ([(0.7, 0.25, 0.25), (0.85, 0.8, 0.6)], 3),
    "refrigerator": ([(0.92, 0.92, 0.93), (0.6, 0.62, 0.65)], 0),
    "shower curtain": ([(0.75, 0.85, 0.9)], 3),
    "toilet": ([(0.96, 0.96, 0.96)], 0),
    "sink": ([(0.9, 0.9, 0.92)], 0),
    "bathtub": ([(0.95, 0.95, 0.95)], 0),
    "otherfurniture": ([(0.5, 0.5, 0.3), (0.3, 0.5, 0.5)], 1),
}


@dataclass
class Instance:
    id: int  # 1-based, unique in the scene
    cls: str
    albedo: Tuple[float, float, float]
    pattern: int
    touches: List[int] = field(default_factory=list)

    @property
    def stuff(self) -> bool:
        return self.cls in STUFF_CLASSES


@dataclass
class Room:
    x0: float
    y0: float
    w: float
    l: float
    kind: str

    @property
    def center(self) -> np.ndarray:
        return np.array([self.x0 + self.w / 2, self.y0 + self.l / 2])


@dataclass
class Scene:
    name: str
    instances: List[Instance] = field(default_factory=list)
    prims: List[dict] = field(default_factory=list)  # {"type", "center", "half", "yaw", "instance"}
    rooms: List[Room] = field(default_factory=list)
    doorways: List[Tuple[float, float]] = field(default_factory=list)  # (x, y) of openings between rooms

    def add_instance(self, cls: str, rng: np.random.Generator) -> Instance:
        palette, pattern = MATERIALS[cls]
        base = np.array(palette[rng.integers(len(palette))])
        albedo = tuple(np.clip(base * rng.uniform(0.9, 1.1, 3), 0.03, 0.97))
        inst = Instance(len(self.instances) + 1, cls, albedo, pattern)
        self.instances.append(inst)
        return inst

    def box(self, inst: Instance, center, half, yaw: float = 0.0) -> None:
        self.prims.append(dict(type=BOX, center=tuple(center), half=tuple(half), yaw=yaw, instance=inst.id))

    def cylinder(self, inst: Instance, center, radius: float, half_height: float) -> None:
        self.prims.append(dict(type=CYLINDER, center=tuple(center), half=(radius, radius, half_height),
                               yaw=0.0, instance=inst.id))

    def plane(self, inst: Instance, point, normal) -> None:
        self.prims.append(dict(type=PLANE, center=tuple(point), half=tuple(normal), yaw=0.0, instance=inst.id))

    def touch(self, a: Instance, b: Instance) -> None:
        if b.id not in a.touches:
            a.touches.append(b.id)
        if a.id not in b.touches:
            b.touches.append(a.id)

    def arrays(self) -> dict:
        """The primitive arrays of ``kernels.raycast`` plus each primitive's instance id."""
        P = len(self.prims)
        out = dict(ptype=np.zeros(P, np.int32), center=np.zeros((P, 3), np.float32),
                   half=np.zeros((P, 3), np.float32), rot=np.zeros((P, 2), np.float32),
                   instance=np.zeros(P, np.int32))
        for i, p in enumerate(self.prims):
            out["ptype"][i] = p["type"]
            out["center"][i] = p["center"]
            out["half"][i] = p["half"]
            out["rot"][i] = (np.cos(p["yaw"]), np.sin(p["yaw"]))
            out["instance"][i] = p["instance"]
        return out

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "instances": [dict(id=i.id, cls=i.cls, albedo=list(i.albedo), pattern=i.pattern, touches=i.touches)
                          for i in self.instances],
            "primitives": [dict(p, center=list(p["center"]), half=list(p["half"])) for p in self.prims],
            "rooms": [dict(x0=r.x0, y0=r.y0, w=r.w, l=r.l, kind=r.kind) for r in self.rooms],
        }


# -- furniture builders: each adds one instance (or a few) at (x, y) facing yaw ---------------------------
def _rot(yaw: float, dx: float, dy: float) -> Tuple[float, float]:
    c, s = np.cos(yaw), np.sin(yaw)
    return c * dx - s * dy, s * dx + c * dy


def add_table(sc: Scene, rng, x, y, yaw, cls="table", hw=None, hl=None, height=0.75) -> Tuple[Instance, float, float]:
    inst = sc.add_instance(cls, rng)
    hw = hw or rng.uniform(0.45, 0.75)
    hl = hl or rng.uniform(0.35, 0.5)
    sc.box(inst, (x, y, height - 0.02), (hw, hl, 0.02), yaw)
    for sx in (-1, 1):
        for sy in (-1, 1):
            dx, dy = _rot(yaw, sx * (hw - 0.06), sy * (hl - 0.06))
            sc.box(inst, (x + dx, y + dy, (height - 0.04) / 2), (0.025, 0.025, (height - 0.04) / 2), yaw)
    if cls == "desk":  # a drawer block under one side
        dx, dy = _rot(yaw, hw - 0.22, 0.0)
        sc.box(inst, (x + dx, y + dy, (height - 0.04) / 2), (0.18, hl - 0.04, (height - 0.04) / 2), yaw)
    return inst, hw, hl


def add_chair(sc: Scene, rng, x, y, yaw) -> Instance:
    """Chair at (x, y) whose front faces direction yaw (the back is on the -yaw side)."""
    inst = sc.add_instance("chair", rng)
    s = rng.uniform(0.2, 0.24)
    seat_h = 0.45
    sc.box(inst, (x, y, seat_h), (s, s, 0.03), yaw)
    bx, by = _rot(yaw, -s + 0.025, 0.0)
    sc.box(inst, (x + bx, y + by, seat_h + 0.25), (0.025, s, 0.22), yaw)
    for sx in (-1, 1):
        for sy in (-1, 1):
            dx, dy = _rot(yaw, sx * (s - 0.03), sy * (s - 0.03))
            sc.box(inst, (x + dx, y + dy, (seat_h - 0.03) / 2), (0.02, 0.02, (seat_h - 0.03) / 2), yaw)
    return inst


def add_block(sc: Scene, rng, cls, x, y, yaw, hw, hd, height, z0=0.0) -> Instance:
    """A solid piece (cabinet, bookshelf, refrigerator, counter, bathtub ...): one box on the floor."""
    inst = sc.add_instance(cls, rng)
    sc.box(inst, (x, y, z0 + height / 2), (hw, hd, height / 2), yaw)
    return inst


def add_sofa(sc: Scene, rng, x, y, yaw) -> Instance:
    inst = sc.add_instance("sofa", rng)
    hw, hd = rng.uniform(0.8, 1.1), 0.42
    sc.box(inst, (x, y, 0.22), (hw, hd, 0.22), yaw)
    bx, by = _rot(yaw, 0.0, -hd + 0.1)
    sc.box(inst, (x + bx, y + by, 0.6), (hw, 0.1, 0.2), yaw)
    for s in (-1, 1):
        ax, ay = _rot(yaw, s * (hw - 0.1), 0.0)
        sc.box(inst, (x + ax, y + ay, 0.55), (0.1, hd, 0.12), yaw)
    return inst


def add_bed(sc: Scene, rng, x, y, yaw) -> Instance:
    inst = sc.add_instance("bed", rng)
    hw, hl = 0.75, 1.0
    sc.box(inst, (x, y, 0.25), (hw, hl, 0.25), yaw)
    hx, hy = _rot(yaw, 0.0, -hl + 0.04)
    sc.box(inst, (x + hx, y + hy, 0.55), (hw, 0.04, 0.55), yaw)
    return inst


def add_toilet(sc: Scene, rng, x, y, yaw) -> Instance:
    inst = sc.add_instance("toilet", rng)
    bx, by = _rot(yaw, 0.0, 0.12)
    sc.cylinder(inst, (x + bx, y + by, 0.2), 0.19, 0.2)
    tx, ty = _rot(yaw, 0.0, -0.15)
    sc.box(inst, (x + tx, y + ty, 0.55), (0.2, 0.09, 0.2), yaw)
    return inst


def add_stool(sc: Scene, rng, x, y) -> Instance:
    inst = sc.add_instance("otherfurniture", rng)
    sc.cylinder(inst, (x, y, 0.25), rng.uniform(0.16, 0.22), 0.25)
    return inst


# -- rooms ------------------------------------------------------------------------------------------------
class WallSlots:
    """1D free intervals along each wall of a room, to place wall-side furniture without overlaps."""

    def __init__(self, room: Room, margin: float = 0.1):
        self.room = room
        self.free = {w: [(margin, self.length(w) - margin)] for w in range(4)}

    def length(self, wall: int) -> float:
        return self.room.w if wall in (0, 2) else self.room.l

    def take(self, wall: int, width: float, rng, at: Optional[float] = None) -> Optional[float]:
        """Reserve ``width`` metres on ``wall``; returns the centre coordinate along it, or None."""
        cands = [(a, b) for a, b in self.free[wall] if b - a >= width]
        if not cands:
            return None
        a, b = cands[rng.integers(len(cands))]
        c = at if at is not None and a + width / 2 <= at <= b - width / 2 else rng.uniform(a + width / 2, b - width / 2)
        self.free[wall].remove((a, b))
        for lo, hi in ((a, c - width / 2), (c + width / 2, b)):
            if hi - lo > 0.05:
                self.free[wall].append((lo, hi))
        return c

    def place(self, wall: int, s: float, depth: float) -> Tuple[float, float, float]:
        """World (x, y) at distance ``depth`` from the wall, and the yaw facing into the room."""
        r = self.room
        if wall == 0:  # y = y0, facing +y
            return r.x0 + s, r.y0 + depth, 0.0
        if wall == 1:  # x = x0 + w, facing -x
            return r.x0 + r.w - depth, r.y0 + s, np.pi / 2
        if wall == 2:  # y = y0 + l, facing -y
            return r.x0 + r.w - s, r.y0 + r.l - depth, np.pi
        return r.x0 + depth, r.y0 + r.l - s, -np.pi / 2  # x = x0, facing +x


def _wall_item(sc: Scene, slots: WallSlots, rng, cls: str, width: float, z0: float, height: float,
               protrude: float, wall: Optional[int] = None, at: Optional[float] = None) -> Optional[Tuple[Instance, int, float]]:
    walls = [wall] if wall is not None else list(rng.permutation(4))
    for w in walls:
        s = slots.take(int(w), width, rng, at)
        if s is None:
            continue
        x, y, yaw = slots.place(int(w), s, protrude / 2)
        inst = sc.add_instance(cls, rng)
        # yaw faces the room; the item's width runs along the wall (local x), thickness along local y.
        sc.box(inst, (x, y, z0 + height / 2), (width / 2, protrude / 2, height / 2), yaw)
        return inst, int(w), s
    return None


def _floor_item(sc: Scene, slots: WallSlots, rng, cls: str, width: float, depth: float, height: float,
                wall: Optional[int] = None) -> Optional[Tuple[Instance, int, float]]:
    walls = [wall] if wall is not None else list(rng.permutation(4))
    for w in walls:
        s = slots.take(int(w), width + 0.02, rng)
        if s is None:
            continue
        x, y, yaw = slots.place(int(w), s, depth / 2 + 0.005)
        return add_block(sc, rng, cls, x, y, yaw, width / 2, depth / 2, height), int(w), s
    return None


def _take_any(slots: WallSlots, rng, width: float) -> Optional[Tuple[int, float]]:
    """Reserve ``width`` on the first wall (in random order) that has room: (wall, position) or None."""
    for w in rng.permutation(4):
        s = slots.take(int(w), width, rng)
        if s is not None:
            return int(w), s
    return None


def _take_place(slots: WallSlots, rng, width: float, depth: float) -> Optional[Tuple[float, float, float]]:
    """``_take_any``'s slot, placed ``depth`` in front of its wall: the (x, y, yaw) of a piece standing there,
    or None where no wall has room."""
    got = _take_any(slots, rng, width)
    return None if got is None else slots.place(got[0], got[1], depth)


def _with_sink(sc: Scene, slots: WallSlots, rng, piece: Tuple[str, float, float, float], inset: float,
               sink: Tuple[float, float, float]) -> None:
    """A floor piece (class, width, depth, height) against a wall with a sink block on top, touching it: the
    sink's half width, half length and height ``sink``, its centre ``inset`` in front of the wall."""
    got = _floor_item(sc, slots, rng, *piece)
    if got:
        base, w, s = got
        x, y, yaw = slots.place(w, s, inset)
        sc.touch(add_block(sc, rng, "sink", x, y, yaw, *sink, z0=piece[3]), base)


def build_shell(sc: Scene, rng, rooms: List[Room], wall_insts: Optional[dict] = None) -> None:
    """Floor and ceiling planes, and for each room its four walls (doorways cut where rooms meet)."""
    floor = sc.add_instance("floor", rng)
    sc.plane(floor, (0, 0, 0), (0, 0, 1))
    ceiling = sc.add_instance("ceiling", rng)
    sc.plane(ceiling, (0, 0, ROOM_HEIGHT), (0, 0, -1))
    H = ROOM_HEIGHT
    t = WALL_T
    for k, r in enumerate(rooms):
        walls = []
        # south (y0) and north (y0 + l) walls
        for y in (r.y0 - t / 2, r.y0 + r.l + t / 2):
            w = sc.add_instance("wall", rng)
            sc.box(w, (r.x0 + r.w / 2, y, H / 2), (r.w / 2 + t, t / 2, H / 2))
            walls.append(w)
        # west wall only for the first room (shared walls are built once); east wall always
        for side, x in (("w", r.x0 - t / 2), ("e", r.x0 + r.w + t / 2)):
            if side == "w" and k > 0:
                continue
            w = sc.add_instance("wall", rng)
            if side == "e" and k < len(rooms) - 1:
                # doorway 0.9 m wide, 2.1 m high, centred on the room's centre line
                yc = r.y0 + r.l / 2
                lo, hi = yc - 0.45, yc + 0.45
                sc.box(w, (x, (r.y0 + lo) / 2, H / 2), (t / 2, (lo - r.y0) / 2 + t, H / 2))
                sc.box(w, (x, (hi + r.y0 + r.l) / 2, H / 2), (t / 2, (r.y0 + r.l - hi) / 2 + t, H / 2))
                sc.box(w, (x, yc, (2.1 + H) / 2), (t / 2, 0.45, (H - 2.1) / 2))
                sc.doorways.append((x, yc))
            else:
                sc.box(w, (x, r.y0 + r.l / 2, H / 2), (t / 2, r.l / 2 + t, H / 2))
            walls.append(w)
        for a in walls:
            for b in walls:
                if a is not b:
                    sc.touch(a, b)


def furnish(sc: Scene, rng, room: Room, blocked_walls=()) -> None:
    """Populate one room according to its kind; wall items avoid doorway walls in ``blocked_walls``."""
    slots = WallSlots(room)
    for w in blocked_walls:  # keep the doorway region free
        mid = slots.length(w) / 2
        slots.take(w, 1.3, rng, at=mid)
    c = room.center
    kind = room.kind
    # Doors, windows (+ curtains), pictures on the walls.
    _wall_item(sc, slots, rng, "door", 0.9, 0.0, 2.05, 0.05)
    for _ in range(2 if kind in ("living", "bedroom") else 1):
        got = _wall_item(sc, slots, rng, "window", 1.0, 0.9, 1.2, 0.04)
        if got and kind in ("living", "bedroom"):
            win, w, s = got
            for off in (-0.68, 0.68):
                cur = _wall_item(sc, slots, rng, "curtain", 0.3, 0.15, 2.35, 0.08, wall=w, at=s + off)
                if cur:
                    sc.touch(cur[0], win)
    for _ in range(2 if kind != "bath" else 0):
        _wall_item(sc, slots, rng, "picture", rng.uniform(0.4, 0.7), 1.3, rng.uniform(0.35, 0.55), 0.03)
    if kind == "living":
        # Two bookshelves side by side (touching: under-segmentation bait), a cabinet, a sofa.
        spot = _take_place(slots, rng, 1.62, 0.18)
        if spot:
            x, y, yaw = spot
            sc.touch(*[add_block(sc, rng, "bookshelf", x + dx, y + dy, yaw, 0.4, 0.175, 1.8)
                       for dx, dy in (_rot(yaw, off, 0.0) for off in (-0.405, 0.405))])
        _floor_item(sc, slots, rng, "cabinet", 0.9, 0.45, 0.9)
        spot = _take_place(slots, rng, 2.3, 0.43)
        if spot:
            x, y, yaw = spot
            add_sofa(sc, rng, x, y, yaw)
        # Dining group in the middle: a table with chairs touching its edges.
        yaw = float(rng.uniform(-0.3, 0.3))
        table, hw, hl = add_table(sc, rng, c[0], c[1], yaw)
        for sx, sy, cyaw in ((0, -1, np.pi / 2), (0, 1, -np.pi / 2), (-1, 0, 0.0), (1, 0, np.pi)):
            if sx and rng.random() < 0.4:
                continue
            d = (hw + 0.2) if sx else (hl + 0.2)
            dx, dy = _rot(yaw, sx * d, sy * d)
            ch = add_chair(sc, rng, c[0] + dx, c[1] + dy, yaw + cyaw)
            sc.touch(ch, table)
        add_stool(sc, rng, c[0] + rng.choice([-1, 1]) * (hw + 0.9), c[1] + rng.choice([-1, 1]) * 0.6)
    elif kind == "office":
        for _ in range(2):
            spot = _take_place(slots, rng, 1.4, 0.36)
            if spot is None:
                continue
            x, y, yaw = spot
            desk, hw, hl = add_table(sc, rng, x, y, yaw, cls="desk", hw=0.65, hl=0.35)
            dx, dy = _rot(yaw, 0.0, hl + 0.2)
            ch = add_chair(sc, rng, x + dx, y + dy, yaw - np.pi / 2)
            sc.touch(ch, desk)
        _floor_item(sc, slots, rng, "bookshelf", 0.8, 0.35, 1.8)
        _floor_item(sc, slots, rng, "cabinet", 0.6, 0.45, 1.0)
        add_stool(sc, rng, c[0] + 0.3, c[1] - 0.2)
    elif kind == "bedroom":
        spot = _take_place(slots, rng, 1.7, 1.0)
        if spot:
            x, y, yaw = spot
            add_bed(sc, rng, x, y, yaw)
        _floor_item(sc, slots, rng, "cabinet", 0.5, 0.4, 0.55)
        _floor_item(sc, slots, rng, "cabinet", 1.0, 0.55, 1.9)
        _floor_item(sc, slots, rng, "desk", 1.0, 0.55, 0.75)
    elif kind == "kitchen":
        _with_sink(sc, slots, rng, ("counter", 2.0, 0.6, 0.9), 0.3, (0.3, 0.22, 0.08))
        _floor_item(sc, slots, rng, "refrigerator", 0.75, 0.7, 1.8)
        _floor_item(sc, slots, rng, "cabinet", 0.8, 0.45, 0.9)
        table, hw, hl = add_table(sc, rng, c[0], c[1], 0.0, hw=0.5, hl=0.4)
        for sy in (-1, 1):
            ch = add_chair(sc, rng, c[0], c[1] + sy * (hl + 0.2), -sy * np.pi / 2)
            sc.touch(ch, table)
    elif kind == "bath":
        got = _floor_item(sc, slots, rng, "bathtub", 1.6, 0.75, 0.55)
        if got:
            tub, w, s = got
            _wall_item(sc, slots, rng, "shower curtain", 1.0, 0.55, 1.5, 0.06, wall=(w + 1) % 4)
        spot = _take_place(slots, rng, 0.6, 0.3)
        if spot:
            x, y, yaw = spot
            add_toilet(sc, rng, x, y, yaw)
        _with_sink(sc, slots, rng, ("cabinet", 0.7, 0.45, 0.8), 0.22, (0.22, 0.18, 0.1))


def _row(sc: Scene, rng, slots: WallSlots, cls: str, n: int, width: float, depth: float, height: float,
         z0: float = 0.0) -> List[Instance]:
    """``n`` pieces of ``cls`` side by side against one wall, each touching the next (one block each)."""
    spot = _take_place(slots, rng, n * width + 0.02, depth / 2 + 0.005)
    if spot is None:
        return []
    x, y, yaw = spot
    out = []
    for k in range(n):
        dx, dy = _rot(yaw, (k - (n - 1) / 2) * width, 0.0)
        out.append(add_block(sc, rng, cls, x + dx, y + dy, yaw, width / 2 - 0.002, depth / 2, height, z0))
    for a, b in zip(out, out[1:]):
        sc.touch(a, b)
    return out


def furnish_cluttered(sc: Scene, rng, room: Room) -> None:
    """A room as ScanNet rooms are: rows of touching same-class pieces, objects on objects, furniture against
    every wall. Bookshelves in a row; a kitchenette (cabinet | counter with a sink on it and a wall cabinet
    above | cabinet | refrigerator, all touching); two desks side by side with a monitor on each and a chair
    tucked against each; a sofa with a coffee table; a dining table with six chairs, touching it and, along
    its long sides, each other."""
    slots = WallSlots(room)
    c = room.center
    _wall_item(sc, slots, rng, "door", 0.9, 0.0, 2.05, 0.05)
    # the kitchenette: the longest row first, while every wall is free
    spot = _take_place(slots, rng, 3.6, 0.3)
    if spot:
        x, y, yaw = spot
        pieces = []
        for cls, width, depth, height, off in (("cabinet", 0.6, 0.45, 0.9, -1.5), ("counter", 1.6, 0.6, 0.9, -0.4),
                                               ("cabinet", 0.6, 0.45, 0.9, 0.7), ("refrigerator", 0.75, 0.7, 1.8, 1.375)):
            dx, dy = _rot(yaw, off, -0.3 + depth / 2)
            pieces.append(add_block(sc, rng, cls, x + dx, y + dy, yaw, width / 2 - 0.002, depth / 2, height))
        for a, b in zip(pieces, pieces[1:]):
            sc.touch(a, b)
        counter = pieces[1]
        dx, dy = _rot(yaw, -0.4, 0.02)
        sink = add_block(sc, rng, "sink", x + dx, y + dy, yaw, 0.28, 0.2, 0.1, z0=0.9)
        sc.touch(sink, counter)
        dx, dy = _rot(yaw, -0.4, -0.3 + 0.17)
        upper = add_block(sc, rng, "cabinet", x + dx, y + dy, yaw, 0.78, 0.17, 0.6, z0=1.5)
        sc.touch(upper, counter)
    _row(sc, rng, slots, "bookshelf", 3, 0.8, 0.35, float(rng.uniform(1.7, 2.0)))
    spot = _take_place(slots, rng, 2.44, 0.3)
    if spot:
        x, y, yaw = spot
        desks = []
        for off in (-0.61, 0.61):
            dx, dy = _rot(yaw, off, 0.0)
            desk, hw, hl = add_table(sc, rng, x + dx, y + dy, yaw, cls="desk", hw=0.6, hl=0.3)
            mx, my = _rot(yaw, off + rng.uniform(-0.2, 0.2), -0.12)
            monitor = add_block(sc, rng, "otherfurniture", x + mx, y + my, yaw, 0.27, 0.03, 0.35, z0=0.75)
            sc.touch(monitor, desk)
            cx_, cy_ = _rot(yaw, off, hl + 0.2)
            chair = add_chair(sc, rng, x + cx_, y + cy_, yaw - np.pi / 2)
            sc.touch(chair, desk)
            desks.append(desk)
        sc.touch(*desks)
    spot = _take_place(slots, rng, 2.3, 0.43)
    if spot:
        x, y, yaw = spot
        add_sofa(sc, rng, x, y, yaw)
        tx, ty = _rot(yaw, 0.0, 0.85)
        add_table(sc, rng, x + tx, y + ty, yaw, hw=0.5, hl=0.28, height=0.42)
    win = _wall_item(sc, slots, rng, "window", 1.0, 0.9, 1.2, 0.04)
    if win:
        inst, w, s = win
        for off in (-0.68, 0.68):
            cur = _wall_item(sc, slots, rng, "curtain", 0.3, 0.15, 2.35, 0.08, wall=w, at=s + off)
            if cur:
                sc.touch(cur[0], inst)
    for _ in range(2):
        _wall_item(sc, slots, rng, "picture", rng.uniform(0.4, 0.7), 1.4, rng.uniform(0.35, 0.5), 0.03)
    # dining: two chairs per long side, side by side and touching, one at each end
    yaw = float(rng.uniform(-0.25, 0.25))
    table, hw, hl = add_table(sc, rng, c[0], c[1], yaw, hw=0.8, hl=0.45)
    chairs = []
    for sy, cyaw in ((-1, np.pi / 2), (1, -np.pi / 2)):
        side = []
        for sx in (-0.235, 0.235):
            dx, dy = _rot(yaw, sx, sy * (hl + 0.2))
            side.append(add_chair(sc, rng, c[0] + dx, c[1] + dy, yaw + cyaw))
        sc.touch(*side)
        chairs += side
    for sx, cyaw in ((-1, 0.0), (1, np.pi)):
        dx, dy = _rot(yaw, sx * (hw + 0.2), 0.0)
        chairs.append(add_chair(sc, rng, c[0] + dx, c[1] + dy, yaw + cyaw))
    for ch in chairs:
        sc.touch(ch, table)


SCENE_KINDS = {
    "small": [("living", 4.2, 3.6)],
    "room": [("living", 6.0, 4.8)],
    "cluttered": [("cluttered", 6.6, 5.6)],
    "apartment": [("living", 6.0, 4.8), ("kitchen", 4.2, 4.8), ("bedroom", 4.6, 4.8), ("office", 4.4, 4.8),
                  ("bath", 3.2, 4.8)],
}
DEFAULT_FRAMES = {"small": 60, "room": 300, "cluttered": 300, "apartment": 1200}


def build_scene(kind: str, seed: int) -> Scene:
    """A deterministic procedural scene of ``kind`` (small | room | cluttered | apartment) for ``seed``."""
    if kind not in SCENE_KINDS:
        raise ValueError(f"unknown scene {kind!r}; choose one of {', '.join(SCENE_KINDS)}")
    rng = np.random.default_rng([seed, 17])
    sc = Scene(name=f"{kind}_s{seed}")
    x = 0.0
    for rkind, w, l in SCENE_KINDS[kind]:
        w *= rng.uniform(0.92, 1.08)
        sc.rooms.append(Room(x, 0.0, w, l, rkind))
        x += w + WALL_T
    build_shell(sc, rng, sc.rooms)
    for k, room in enumerate(sc.rooms):
        blocked = []
        if k > 0:
            blocked.append(3)
        if k < len(sc.rooms) - 1:
            blocked.append(1)
        if room.kind == "cluttered":
            furnish_cluttered(sc, rng, room)
        else:
            furnish(sc, rng, room, blocked)
    return sc
