"""The map's quality at the end of a run (quality.json), and which frames the mapper reads between keyframes
and which it never reads (the held-out views)."""
from __future__ import annotations

import logging
from typing import List, Optional

import numpy as np

from ..config import Config
from ..errors import DataError

log = logging.getLogger("onlinepg_ti")


def gap_frames(keyframe: int, keyframe_every: int, insert_every: int, n_frames: int) -> List[int]:
    """The frames after keyframe ``keyframe`` and before the next one that insert Gaussians with
    ``mapping.insert.every`` = ``insert_every`` (> 0): those whose offset from it is a multiple of
    ``insert_every``. Empty when it is 0 (the paper: keyframes only)."""
    if insert_every <= 0:
        return []
    end = min(keyframe + keyframe_every, n_frames)
    return list(range(keyframe + insert_every, end, insert_every))


def held_out_frame(keyframe: int, keyframe_every: int, insert_every: int, n_frames: int) -> Optional[int]:
    """The quality view between keyframe ``keyframe`` and the next: the frame half-way, or, if that one
    inserted Gaussians (``gap_frames``), the frame nearest half-way (the later one first) that the mapper
    never read. None if half-way is past the stream's end or every frame between was read."""
    half = max(keyframe_every // 2, 1)
    mid = keyframe + half
    if mid >= n_frames or half >= keyframe_every:
        return None
    read = set(gap_frames(keyframe, keyframe_every, insert_every, n_frames))
    for d in range(keyframe_every):
        for j in (mid + d, mid - d):
            if keyframe < j < min(keyframe + keyframe_every, n_frames) and j not in read:
                return j
    return None


def map_quality(seq, mapper, cfg: Config) -> dict:
    """PSNR and depth L1 at full resolution on evenly spaced keyframes and frames between keyframes.

    With ``mapping.insert.every`` the frames between keyframes that the mapper read insert Gaussians too, so
    the keyframes-only bound (``kf_seen``, ``psnr_seen_exact``) is joined by the same bound over every frame
    it read (``read_seen``, ``psnr_read_seen_exact``: keyframes and those frames at the optimisation
    resolution, as the keyframes are kept; the frames are re-read here unless ``gap_history`` kept them)."""
    from ..mapping.quality import keyframe_seen, seen_bound, summarize_views, view_quality
    from ..raster.rasterizer import Camera

    def pick(idx: List[int]) -> List[int]:
        k = cfg.mapping.quality_views
        if k <= 0 or not idx:
            return []
        return [idx[j] for j in sorted(set(np.linspace(0, len(idx) - 1, min(k, len(idx))).round().astype(int)))]

    mapped = [k.index for k in mapper.keyframes]
    m = cfg.mapping
    between = [j for j in (held_out_frame(i, m.keyframe_every, m.insert.every, len(seq)) for i in mapped)
               if j is not None]
    result = {}
    views = (("keyframes", pick(mapped)), ("non_keyframes", pick(between)))
    kfs = [(k.depth, k.camera) for k in mapper.keyframes]
    read = list(kfs)  # (depth, camera) of every frame the mapper read: the keyframes, then the gap frames
    kept = {v.index: v for v in mapper.gap_views}  # gap_history keeps them as views: no need to re-read those
    for j in mapper.gap_read if any(idx for _, idx in views) else []:
        if j in kept:
            read.append((kept[j].depth, kept[j].camera))
            continue
        try:
            f = seq.load(j)
        except DataError as exc:
            log.warning("quality: frame %d left out of read_seen: %s", j, exc)
            continue
        v = mapper.view(f.index, f.stem, f.rgb, f.depth, f.pose, f.intrinsics, keep_full=False)
        read.append((v.depth, v.camera))
    for name, idx in views:
        rows = []
        for i in idx:
            try:
                f = seq.load(i)
            except DataError as exc:
                log.warning("quality: skipping %s", exc)
                continue
            cam = Camera.from_intrinsics(f.pose, f.intrinsics)
            out = mapper.render(cam)
            q = view_quality(out, f.rgb, f.depth, keyframe_seen(f.depth, cam, kfs), cfg.mapping.depth.eval,
                             cfg.mapping.depth.alpha_floor)
            if mapper.gap_read:
                q["read_seen"], q["psnr_read_seen_exact"] = seen_bound(out, f.rgb, f.depth,
                                                                       keyframe_seen(f.depth, cam, read))
            rows.append({"frame": int(i), "stem": f.stem, **{k: round(v, 4) for k, v in q.items()}})
        result[name] = {**summarize_views(rows), "frames": rows}
    return result
