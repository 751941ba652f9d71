"""Camera trajectories that cover each room and revisit its objects, then pass through doorways.

Per room: one loop high up looking across the room (sees the far walls and the middle), a second, lower
and reversed loop looking outwards at the walls (revisits everything from other angles). Between rooms the
camera walks through the doorway looking ahead. Poses are camera-to-world, OpenCV axes.
"""
from __future__ import annotations

from typing import List

import numpy as np

from .scene import Scene


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose at ``eye`` looking at ``target`` with world z up (x right, y down, z forward)."""
    fwd = target - eye
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, fwd, eye
    return T


def _room_loops(room, n: int, phase: float) -> List[np.ndarray]:
    c = room.center
    poses = []
    n1 = n // 2
    for k in range(n):
        if k < n1:
            s = k / n1
            th = phase + 2 * np.pi * s
            p = c + np.array([0.28 * room.w * np.cos(th), 0.28 * room.l * np.sin(th)])
            eye = np.array([p[0], p[1], 1.55 + 0.05 * np.sin(3 * th)])
            tgt2 = c - 1.3 * (p - c)
            # now and then look up, so that keyframes see the ceiling too
            target = np.array([tgt2[0], tgt2[1], 0.75 + 0.25 * np.sin(2 * th) + 1.2 * max(0.0, np.sin(5 * th)) ** 4])
        else:
            s = (k - n1) / max(n - n1, 1)
            th = phase + np.pi / 3 - 2 * np.pi * s
            p = c + np.array([0.24 * room.w * np.cos(th), 0.24 * room.l * np.sin(th)])
            eye = np.array([p[0], p[1], 1.35 + 0.05 * np.cos(2 * th)])
            # Across the room again, but turned by ~50 degrees and lower: the same objects from new angles.
            a = 0.87
            d = -(p - c)
            d = np.array([np.cos(a) * d[0] - np.sin(a) * d[1], np.sin(a) * d[0] + np.cos(a) * d[1]])
            tgt2 = p + 1.6 * d
            target = np.array([tgt2[0], tgt2[1], 0.55 + 0.25 * np.sin(3 * th)])
        poses.append(look_at(eye, target))
    return poses


def _transit(a: np.ndarray, door: tuple, b: np.ndarray, n: int) -> List[np.ndarray]:
    """Walk from eye ``a`` through the doorway to eye ``b``, looking ahead along the way."""
    dx, dy = door
    pts = np.array([a[:2], [dx - 0.9, dy], [dx + 0.9, dy], b[:2]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0], np.cumsum(seg)])
    poses = []
    for k in range(n):
        d = cum[-1] * (k + 0.5) / n
        j = min(np.searchsorted(cum, d, side="right") - 1, len(seg) - 1)
        p = pts[j] + (pts[j + 1] - pts[j]) * (d - cum[j]) / max(seg[j], 1e-9)
        ahead = pts[min(j + 1, len(pts) - 1)] + (pts[min(j + 2, len(pts) - 1)] - pts[j + 1]) * 0.3
        if np.linalg.norm(ahead - p) < 0.3:
            ahead = p + (pts[-1] - pts[0]) / np.linalg.norm(pts[-1] - pts[0])
        poses.append(look_at(np.array([p[0], p[1], 1.5]), np.array([ahead[0], ahead[1], 1.2])))
    return poses


def make_trajectory(scene: Scene, n_frames: int, seed: int) -> np.ndarray:
    """``n_frames`` camera-to-world poses (n, 4, 4) over all rooms of ``scene``."""
    rng = np.random.default_rng([seed, 29])
    rooms = scene.rooms
    n_transit = 0 if len(rooms) == 1 else max(8, n_frames // (12 * len(rooms)))
    n_rooms_total = n_frames - n_transit * (len(rooms) - 1)
    areas = np.array([r.w * r.l for r in rooms])
    per_room = np.floor(n_rooms_total * areas / areas.sum()).astype(int)
    per_room[-1] += n_rooms_total - per_room.sum()
    poses: List[np.ndarray] = []
    for k, room in enumerate(rooms):
        # Later rooms start their loop where the doorway transit ends (west side, phase pi).
        phase = float(rng.uniform(0, 2 * np.pi)) if k == 0 else np.pi
        loop = _room_loops(room, int(per_room[k]), phase=phase)
        poses += loop
        if k + 1 < len(rooms):
            nxt = rooms[k + 1]
            start = loop[-1][:3, 3]
            end = np.array([nxt.center[0] - 0.28 * nxt.w, nxt.center[1], 1.5])
            poses += _transit(start, scene.doorways[k], end, n_transit)
    return np.stack(poses[:n_frames])
