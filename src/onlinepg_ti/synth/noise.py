"""Noise models of the 2D priors: what CropFormer/EntitySeg masks and LSeg/CLIP features get wrong.

Masks (per keyframe, from the exact instance map): ids that are random per frame; over-segmentation of
walls, floors and big objects; under-segmentation of touching objects; wobbly boundaries; dropped small
masks; spurious masks. Features (at 1/4 resolution): the class's text prototype + a modality offset shared
by all image features (CLIP's image-text gap) + per-instance, per-view and per-pixel noise, blurred at
boundaries, and now and then the prototype of a similar class. ``clean`` is the oracle: exact masks (ids still
random per frame) and the exact prototype.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from .scene import CLASSES, EXTRA_VOCABULARY


@dataclass(frozen=True)
class NoiseModel:
    boundary_px: float = 0.0  # amplitude of the boundary displacement field
    split_big: float = 0.0  # P(split) for a big mask (things); stuff uses split_stuff
    split_stuff: float = 0.0
    merge_touching: float = 0.0  # P(merge) for a visible touching pair
    drop_small: float = 0.0  # P(drop) for a mask under SMALL_FRACTION of the image
    drop_any: float = 0.0
    spurious: float = 0.0  # mean number of spurious masks per frame
    feat_instance: float = 0.0  # norm of the per-instance feature noise (fixed over views)
    feat_view: float = 0.0  # per (view, instance)
    feat_pixel: float = 0.0  # per pixel
    modality: float = 0.0  # norm of the image-text offset
    confusion: float = 0.0  # P(a (view, instance) takes a similar class's prototype)
    drift: float = 0.0  # P(an instance is seen, in every view, as partly a similar class: LSeg's systematic errors)
    blur: int = 0  # box-blur radius of the feature map, in feature cells
    confidence: bool = False  # write confidence maps
    # CropFormer-like extras, off in the older presets so their scenes stay byte-identical.
    big_fraction: float = 0.06  # masks above this fraction of the image are "big" (split candidates)
    split_parts: int = 0  # 0: 2-3 parts (2-4 above a quarter of the image); n: 2..n parts
    bleed_px: int = 0  # a mask grows or shrinks by 1..bleed_px pixels ...
    bleed_prob: float = 0.0  # ... with this probability per (view, mask)
    # LSeg-like extras: confusable classes mixed inside one object, and per-view shifts of every feature.
    mix_field: float = 0.0  # P(an instance has a confusable partner class mixed in by a smooth per-view field)
    mix_max: float = 0.0  # the field's peak weight of the partner's prototype (> 0.5 flips the argmax there)
    view_shift: float = 0.0  # norm of one random offset per view, added to every feature of that view


NOISE_PRESETS: Dict[str, NoiseModel] = {
    "clean": NoiseModel(),
    "realistic": NoiseModel(boundary_px=2.5, split_big=0.35, split_stuff=0.6, merge_touching=0.3,
                            drop_small=0.4, drop_any=0.03, spurious=1.0, feat_instance=0.35, feat_view=0.25,
                            feat_pixel=0.35, modality=0.6, confusion=0.08, drift=0.25, blur=1, confidence=True),
    "harsh": NoiseModel(boundary_px=5.0, split_big=0.6, split_stuff=0.85, merge_touching=0.55, drop_small=0.7,
                        drop_any=0.08, spurious=3.0, feat_instance=0.5, feat_view=0.4, feat_pixel=0.5,
                        modality=0.8, confusion=0.2, drift=0.45, blur=2, confidence=True),
    # Real-room rates (issue 29): big objects split into 2-4 parts in half the views, touching neighbours merged
    # now and then, bleeding boundaries; features blurred across edges, confusable classes mixed within objects.
    "hard": NoiseModel(boundary_px=2.0, split_big=0.5, split_stuff=0.7, merge_touching=0.25, drop_small=0.5,
                       drop_any=0.04, spurious=1.5, feat_instance=0.35, feat_view=0.3, feat_pixel=0.35,
                       modality=0.6, confusion=0.06, drift=0.2, blur=2, confidence=True, big_fraction=0.03,
                       split_parts=4, bleed_px=4, bleed_prob=0.5, mix_field=0.35, mix_max=0.8, view_shift=0.15),
}
SMALL_FRACTION = 0.004
FEATURE_DOWNSAMPLE = 4

# Designed cosine similarities between text prototypes (CLIP text embeddings of related words are close).
SIMILAR = {
    ("table", "desk"): 0.8, ("cabinet", "bookshelf"): 0.7, ("wall", "ceiling"): 0.75, ("curtain", "shower curtain"): 0.8,
    ("sofa", "chair"): 0.6, ("bed", "sofa"): 0.55, ("counter", "table"): 0.6, ("counter", "cabinet"): 0.55,
    ("sink", "bathtub"): 0.6, ("toilet", "sink"): 0.55, ("window", "picture"): 0.5, ("refrigerator", "cabinet"): 0.55,
    ("otherfurniture", "cabinet"): 0.5, ("door", "wall"): 0.45, ("floor", "rug"): 0.7, ("desk", "monitor"): 0.4,
    ("window", "curtain"): 0.5, ("chair", "otherfurniture"): 0.45,
}
BASE_SIMILARITY = 0.2  # CLIP text embeddings of unrelated nouns still share a common direction
VOCAB_SEED = 20240611  # the "text encoder" is the same for every scene


def vocabulary() -> List[str]:
    return CLASSES + EXTRA_VOCABULARY


def text_prototypes(dim: int) -> np.ndarray:
    """Unit text embeddings (N, dim) whose Gram matrix approximates the designed similarities."""
    names = vocabulary()
    n = len(names)
    S = np.full((n, n), BASE_SIMILARITY)
    idx = {nm: i for i, nm in enumerate(names)}
    for (a, b), s in SIMILAR.items():
        S[idx[a], idx[b]] = S[idx[b], idx[a]] = s
    np.fill_diagonal(S, 1.0)
    w, V = np.linalg.eigh(S)
    w = np.clip(w, 1e-3, None)
    X = V * np.sqrt(w)  # rows: n vectors in R^n with Gram ~ S
    rng = np.random.default_rng(VOCAB_SEED)
    if dim >= n:
        Q, _ = np.linalg.qr(rng.standard_normal((dim, n)))
        E = X @ Q.T
    else:  # fewer dims than words: keep the strongest components
        order = np.argsort(w)[::-1][:dim]
        E = X[:, order]
    return (E / np.linalg.norm(E, axis=1, keepdims=True)).astype(np.float32)


def modality_offset(dim: int) -> np.ndarray:
    rng = np.random.default_rng(VOCAB_SEED + 1)
    v = rng.standard_normal(dim)
    return (v / np.linalg.norm(v)).astype(np.float32)


def similar_class(protos: np.ndarray, c: int, rng: np.random.Generator) -> int:
    """One of the three classes of the scene most similar to ``c`` (60/25/15 %)."""
    sims = protos @ protos[c]
    sims[c] = -np.inf
    sims[len(CLASSES):] = -np.inf  # confusions stay within the scene's classes
    top = np.argsort(sims)[::-1][:3]
    return int(top[rng.choice(3, p=[0.6, 0.25, 0.15])])


def instance_drifts(class_of: Dict[int, int], protos: np.ndarray, model: NoiseModel,
                    rng: np.random.Generator) -> Dict[int, Tuple[int, float]]:
    """Per instance, with probability ``model.drift``: (similar class, mixing weight in [0.35, 0.65]).

    The drift is fixed for the whole sequence, so fusing more views cannot average it away.
    """
    out = {}
    for m, c in sorted(class_of.items()):
        if model.drift > 0 and rng.random() < model.drift:
            out[m] = (similar_class(protos, c, rng), float(rng.uniform(0.35, 0.65)))
    return out


def _random_unit(rng, shape, dim) -> np.ndarray:
    v = rng.standard_normal(shape + (dim,)).astype(np.float32)
    return v / np.sqrt(dim)  # E|v| ~ 1


def _smooth_field(rng, h, w, amp, cells=12) -> np.ndarray:
    import cv2

    coarse = rng.standard_normal((cells, cells)).astype(np.float32)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC) * amp


def _bleed(lab: np.ndarray, model: NoiseModel, rng: np.random.Generator) -> np.ndarray:
    """Boundaries that bleed: per mask, with ``bleed_prob``, grow into neighbours or shrink, by 1..bleed_px px."""
    import cv2

    out = lab.copy()
    for m in np.unique(lab[lab > 0]).tolist():
        if rng.random() >= model.bleed_prob:
            continue
        r = int(rng.integers(1, model.bleed_px + 1))
        kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        mask = (lab == m).astype(np.uint8)
        if rng.random() < 0.5:
            out[(cv2.dilate(mask, kernel) > 0) & (out != m)] = m
        else:
            out[(mask > 0) & (cv2.erode(mask, kernel) == 0) & (out == m)] = 0
    return out


def instance_mixes(class_of: Dict[int, int], stuff_of: Dict[int, bool], drifts: Dict[int, Tuple[int, float]],
                   protos: np.ndarray, model: NoiseModel, rng: np.random.Generator) -> Dict[int, int]:
    """Per object (not stuff, not drifted), with probability ``model.mix_field``: the confusable class mixed
    into it in every view (table/desk, cabinet/counter, sofa/chair: ``SIMILAR``)."""
    return {m: similar_class(protos, c, rng) for m, c in sorted(class_of.items())
            if model.mix_field > 0 and not stuff_of.get(m) and m not in drifts and rng.random() < model.mix_field}


def noisy_masks(inst_map: np.ndarray, stuff_of: Dict[int, bool], touches: Dict[int, List[int]],
                model: NoiseModel, rng: np.random.Generator) -> np.ndarray:
    """One keyframe's 2D instance masks (uint16, 0 = none) from the exact instance map (H, W)."""
    H, W = inst_map.shape
    lab = inst_map.astype(np.int64).copy()
    next_id = int(lab.max()) + 1
    if model.boundary_px > 0:  # wobbly boundaries: read each pixel's label from a displaced pixel
        du = _smooth_field(rng, H, W, model.boundary_px)
        dv = _smooth_field(rng, H, W, model.boundary_px)
        vv, uu = np.mgrid[0:H, 0:W]
        lab = lab[np.clip(np.round(vv + dv).astype(int), 0, H - 1), np.clip(np.round(uu + du).astype(int), 0, W - 1)]
    ids, counts = np.unique(lab[lab > 0], return_counts=True)
    area = dict(zip(ids.tolist(), (counts / (H * W)).tolist()))
    # Under-segmentation: a visible touching pair shares one mask.
    if model.merge_touching > 0:
        for a in ids.tolist():
            for b in touches.get(a, []):
                if b > a and b in area and not stuff_of.get(a) and not stuff_of.get(b) \
                        and rng.random() < model.merge_touching:
                    lab[lab == b] = a
    # Over-segmentation: split big masks by random straight cuts through them.
    ids, counts = np.unique(lab[lab > 0], return_counts=True)
    for m, cnt in zip(ids.tolist(), counts.tolist()):
        frac = cnt / (H * W)
        p = model.split_stuff if stuff_of.get(m) else model.split_big
        if frac < model.big_fraction or rng.random() >= p:
            continue
        vs, us = np.nonzero(lab == m)
        cuts = model.split_parts if model.split_parts else (3 if frac < 0.25 else 4)
        for _ in range(int(rng.integers(1, cuts))):
            k = rng.integers(len(vs))
            ang = rng.uniform(0, np.pi)
            side = (us - us[k]) * np.cos(ang) + (vs - vs[k]) * np.sin(ang) > 0
            cur = lab[vs, us]
            sel = side & (cur == cur[k])
            lab[vs[sel], us[sel]] = next_id
            next_id += 1
    if model.bleed_px > 0 and model.bleed_prob > 0:
        lab = _bleed(lab, model, rng)
    # Dropped masks (mostly small ones): those pixels get no segment.
    ids, counts = np.unique(lab[lab > 0], return_counts=True)
    for m, cnt in zip(ids.tolist(), counts.tolist()):
        p = model.drop_any + (model.drop_small if cnt / (H * W) < SMALL_FRACTION else 0.0)
        if p > 0 and rng.random() < p:
            lab[lab == m] = 0
    # Spurious masks: blobs that claim part of whatever they cover.
    for _ in range(rng.poisson(model.spurious) if model.spurious > 0 else 0):
        cy, cx = rng.uniform(0, H), rng.uniform(0, W)
        ry, rx = rng.uniform(10, 60), rng.uniform(10, 80)
        y0, y1 = int(max(cy - ry, 0)), int(min(cy + ry + 1, H))
        x0, x1 = int(max(cx - rx, 0)), int(min(cx + rx + 1, W))
        vv, uu = np.mgrid[y0:y1, x0:x1]
        blob = ((vv - cy) / ry) ** 2 + ((uu - cx) / rx) ** 2 <= 1
        lab[y0:y1, x0:x1][blob] = next_id
        next_id += 1
    # Random per-frame ids: nothing links id k here to id k in another frame.
    uniq = np.unique(lab)
    uniq = uniq[uniq > 0]
    perm = rng.choice(np.arange(1, 65535), size=len(uniq), replace=False)
    lut = np.zeros(int(lab.max()) + 1, np.int64)
    lut[uniq] = perm
    return lut[lab].astype(np.uint16)


def noisy_features(inst_small: np.ndarray, class_of: Dict[int, int], protos: np.ndarray, offset: np.ndarray,
                   instance_noise: Dict[int, np.ndarray], model: NoiseModel, rng: np.random.Generator,
                   drifts: Optional[Dict[int, Tuple[int, float]]] = None, mixes: Optional[Dict[int, int]] = None):
    """Dense features (h, w, D) float16 and confidence (h, w) float32 or None, from a 1/4-res instance map."""
    import cv2

    h, w = inst_small.shape
    D = protos.shape[1]
    ids = np.unique(inst_small)
    table = np.zeros((int(ids.max()) + 1, D), np.float32)
    for m in ids.tolist():
        if m <= 0:
            continue
        c = class_of[m]
        if model.confusion > 0 and rng.random() < model.confusion:
            f = protos[similar_class(protos, c, rng)].copy()
        elif drifts and m in drifts:
            c2, mix = drifts[m]
            f = (1 - mix) * protos[c] + mix * protos[c2]
        else:
            f = protos[c].copy()
        if model.modality:
            f += model.modality * offset
        if model.feat_instance:
            f += model.feat_instance * instance_noise[m]
        if model.feat_view:
            f += model.feat_view * _random_unit(rng, (), D)
        table[m] = f
    feat = table[np.maximum(inst_small, 0)]
    if mixes and model.mix_max > 0:  # a smooth field in [0, mix_max]: the partner class wins where it passes 1/2
        field = np.clip(_smooth_field(rng, h, w, 0.5, cells=6) + 0.5, 0.0, 1.0) * model.mix_max
        for m, c2 in mixes.items():
            sel = inst_small == m
            if sel.any():
                feat[sel] += field[sel, None] * (protos[c2] - protos[class_of[m]])
    if model.view_shift:
        feat += model.view_shift * _random_unit(rng, (), D)
    if model.feat_pixel:
        feat += model.feat_pixel * _random_unit(rng, (h, w), D)
    if model.blur:
        k = 2 * model.blur + 1
        feat = np.stack([cv2.blur(feat[..., d], (k, k)) for d in range(D)], -1)
    feat /= np.maximum(np.linalg.norm(feat, axis=-1, keepdims=True), 1e-6)
    conf = None
    if model.confidence:
        edge = np.zeros((h, w), bool)
        edge[:, 1:] |= inst_small[:, 1:] != inst_small[:, :-1]
        edge[1:, :] |= inst_small[1:, :] != inst_small[:-1, :]
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        conf = np.where(edge, 0.4, 1.0).astype(np.float32)
    return feat.astype(np.float16), conf
