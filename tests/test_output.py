"""The completed output instance layer (panoptic/output.py) on small hand-built grids with known answers."""
import numpy as np
import pytest

from onlinepg_ti.panoptic.output import absorb_fragments, complete_instances, nearest_source
from onlinepg_ti.panoptic.voxels import pack_keys, same_class_components
from onlinepg_ti.panoptic.voxels import same_label_edges as _edges

FLOOR, CHAIR, SOFA, TABLE = range(4)
STUFF = [True, False, False, False]
E = np.eye(4, dtype=np.float32)


def line_grid(classes, insts):
    """A row of voxels along x (26-neighbours in sequence), one-hot features of their classes."""
    n = len(classes)
    ijk = np.stack([np.arange(n) + 5, np.full(n, 5), np.full(n, 5)], 1)
    keys = pack_keys(ijk)
    order = np.argsort(keys)
    sem = np.asarray(classes, np.int64)[order]
    T = np.asarray(insts, np.int64)[order]
    F = E[np.maximum(sem, 0)].astype(np.float16)
    F[sem < 0] = 0
    C = np.ones(n, np.float32)
    return keys[order], sem, T, F, C


def run(classes, insts, **kw):
    keys, sem, T, F, C = line_grid(classes, insts)
    kw.setdefault("min_voxels", 1)
    return keys, sem, complete_instances(keys, sem, T, F, C, E, STUFF, **kw)


def test_class_flip_inside_an_object_stays_and_takes_the_instance_feature():
    # a chair of 10 voxels, 2 of which read as sofa: the sofa component lies wholly inside the instance
    cls = [CHAIR] * 4 + [SOFA] * 2 + [CHAIR] * 4
    keys, sem, out = run(cls, [0] * 10)
    assert (out.T == 0).all()
    assert out.absorbed == 2 and out.left == 0
    # the absorbed voxels now carry the instance's (chair) feature
    assert np.argmax(out.F.astype(np.float32)[sem == SOFA], axis=1).tolist() == [CHAIR, CHAIR]
    # inplace (the global map's grid(), which owns its copy): the same result, written into F itself
    keys, sem, T, F, C = line_grid(cls, [0] * 10)
    before = F.copy()
    own = complete_instances(keys, sem, T, F, C, E, STUFF, min_voxels=1, inplace=True)
    assert own.F is F and np.array_equal(F, out.F) and np.array_equal(own.T, out.T) and not np.array_equal(F, before)
    assert complete_instances(keys, sem, T, before, C, E, STUFF, min_voxels=1).F is not before


def test_a_neighbour_the_mask_bled_into_leaves_and_becomes_its_own_instance():
    # instance 0 holds a chair (14) and most of a table (8 of 10): the table is bigger than half the chair,
    # so it is a neighbour, not a flip; its voxels leave, and the table becomes an instance of its own
    cls = [CHAIR] * 14 + [TABLE] * 10
    ins = [0] * 22 + [-1] * 2
    keys, sem, out = run(cls, ins)
    chair, table = out.T[sem == CHAIR], out.T[sem == TABLE]
    assert (chair == 0).all()
    assert len(np.unique(table)) == 1 and table[0] not in (0, -1)
    assert out.left == 8 and out.new_instances == 1 and out.absorbed == 0


def test_unlabelled_object_voxels_join_the_nearest_instance_of_their_class():
    # two chairs touching in one chair component, seeds at both ends, the middle unlabelled
    cls = [CHAIR] * 9
    ins = [1, 1, -1, -1, -1, -1, -1, 2, 2]
    keys, sem, out = run(cls, ins)
    assert out.T.tolist() == [1, 1, 1, 1, 1, 2, 2, 2, 2] or out.T.tolist() == [1, 1, 1, 1, 2, 2, 2, 2, 2]
    assert out.grown == 5


def test_stuff_voxels_never_grow_into_an_instance():
    cls = [FLOOR] * 5 + [CHAIR] * 3
    ins = [-1] * 5 + [0] * 3
    keys, sem, out = run(cls, ins)
    assert (out.T[sem == FLOOR] == -1).all() and (out.T[sem == CHAIR] == 0).all()


@pytest.mark.parametrize("floor, expect_new", [(0, 1), (5, 1), (6, 0)])
def test_an_unreached_component_becomes_an_instance_only_from_the_floor(floor, expect_new):
    # a chair instance (10 voxels), the floor between, and a 5-voxel chair island no instance reaches
    cls = [CHAIR] * 10 + [FLOOR] * 3 + [CHAIR] * 5
    ins = [0] * 10 + [-1] * 8
    keys, sem, out = run(cls, ins, min_new_voxels=floor)
    assert np.all(np.diff(keys) > 0)  # key order is the line's order
    island = out.T[-5:]
    assert (out.T[:10] == 0).all() and out.new_instances == expect_new
    assert (island >= 1).all() if expect_new else (island == -1).all()
    assert (out.T[10:13] == -1).all()  # stuff stays without an instance


def test_fragment_joins_its_bigger_same_class_neighbour_only_below_the_ratio():
    cls = [CHAIR] * 13
    ins = [0] * 3 + [1] * 10
    _, _, a = run(cls, ins, fragment_ratio=0.5)
    assert len(np.unique(a.T)) == 1 and a.fragments_merged == 1
    _, _, b = run(cls, ins, fragment_ratio=0.2)
    assert len(np.unique(b.T)) == 2 and b.fragments_merged == 0


def test_size_floor_and_paper_inputs_unchanged_when_everything_agrees():
    cls = [CHAIR] * 5 + [-1] + [SOFA] * 30
    ins = [0] * 5 + [-1] + [1] * 30
    _, sem, out = run(cls, ins, min_voxels=10)
    assert (out.T[sem == CHAIR] == -1).all() and (out.T[sem == SOFA] == 1).all()
    assert out.absorbed == out.left == out.grown == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nearest_source_matches_breadth_first_search(seed):
    rng = np.random.default_rng(seed)
    ijk = np.unique(rng.integers(0, 6, size=(120, 3)), axis=0)
    keys = np.sort(pack_keys(ijk))
    lab = rng.integers(0, 2, len(keys))
    comp = same_class_components(keys, lab)
    src = rng.choice(len(keys), 6, replace=False)
    got = nearest_source(len(keys), _edges(keys, comp), src)
    # oracle: BFS hop distance from every source, over the same graph
    r, c = _edges(keys, comp)
    adj = [[] for _ in keys]
    for x, y in zip(r.tolist(), c.tolist()):
        adj[x].append(y)
        adj[y].append(x)
    dist = np.full((len(src), len(keys)), np.inf)
    for i, s in enumerate(src.tolist()):
        dist[i, s] = 0
        frontier = [s]
        while frontier:
            nxt = []
            for u in frontier:
                for v in adj[u]:
                    if dist[i, v] == np.inf:
                        dist[i, v] = dist[i, u] + 1
                        nxt.append(v)
            frontier = nxt
    best = dist.min(0)
    reach = np.isfinite(best)
    assert ((got >= 0) == reach).all(), f"seed {seed}"
    pos = {int(s): i for i, s in enumerate(src.tolist())}
    got_d = np.array([dist[pos[int(g)], v] if g >= 0 else np.inf for v, g in enumerate(got)])
    assert np.array_equal(got_d[reach], best[reach]), f"seed {seed}"


def test_absorb_fragments_smallest_first_chain():
    # 2 + 5 + 20 in a row, one class: 2 < 0.5*5 joins 5 first, then 7 < 0.5*20 joins 20
    keys, sem, T, F, C = line_grid([CHAIR] * 27, [0] * 2 + [1] * 5 + [2] * 20)
    comp = same_class_components(keys, sem)
    T2, merged = absorb_fragments(keys, comp, T, 0.5)
    assert merged == 2 and len(np.unique(T2)) == 1


def _views(kinds):
    """Keyframes looking down +z at a row of voxels 1 m away: mask 1 over everything ("whole") or masks 1 and
    2 meeting between voxel 9 and voxel 10 ("split")."""
    from onlinepg_ti.io.frame import Intrinsics
    from onlinepg_ti.panoptic.output import KeyframeView

    K = Intrinsics(100.0, 100.0, 2.0, 8.0, 64, 16)
    out = []
    for kind in kinds:
        mask = np.ones((16, 64), np.int32)
        if kind == "split":
            mask[:, 31:] = 2
        out.append(KeyframeView(np.eye(4), K, 1, np.full((16, 64), 1.005, np.float32), mask))
    return out


@pytest.mark.parametrize("threshold, parts", [(0.3, 1), (0.4, 2)])
def test_consensus_merge_joins_what_the_masks_hold_together(threshold, parts):
    from onlinepg_ti.panoptic.output import consensus_merge

    ijk = np.stack([np.arange(20), np.zeros(20, int), np.full(20, 33)], 1)
    keys = pack_keys(ijk)
    T = np.array([1] * 10 + [2] * 10)
    comp = np.zeros(20, np.int64)
    # one view in three keeps the two halves in one mask: consensus 1/3
    T2, merged = consensus_merge(keys, comp, T, _views(["whole", "split", "split"]), 0.03, threshold)
    assert len(np.unique(T2)) == parts and merged == 2 - parts


def test_checkpoint_keeps_the_keyframe_views(tmp_path):
    """The views ``fusion.consensus`` reads are part of a run's state: a resumed run merges as an unbroken one."""
    from onlinepg_ti.config import load_config
    from onlinepg_ti.io.frame import Intrinsics
    from onlinepg_ti.panoptic.output import KeyframeView
    from onlinepg_ti.pipeline.checkpoint import read_checkpoint, write_checkpoint
    from onlinepg_ti.pipeline.stages import GlobalMapStage

    seed = int(np.random.SeedSequence().entropy % 2**31)
    rng = np.random.default_rng(seed)
    cfg = load_config()
    views = {k: KeyframeView(np.eye(4) + rng.normal(size=(4, 4)), Intrinsics(500.0 + k, 501.0, 320.5, 240.5, 640, 480), 4,
                             rng.random((120, 160)).astype(np.float32), rng.integers(0, 9, (120, 160)).astype(np.int32))
             for k in (0, 20, 40)}
    path = tmp_path / "checkpoint.npz"
    stage = GlobalMapStage(cfg, "onlinepg")
    stage.views.views.update(views)
    write_checkpoint(path, cfg, stage.state_dict())
    again = GlobalMapStage(cfg, "onlinepg")
    again.load_state(read_checkpoint(path, cfg))
    back = again.views.views
    assert list(back) == list(views), seed
    for k, v in views.items():
        b = back[k]
        assert np.array_equal(b.pose, v.pose) and b.intrinsics == v.intrinsics and b.vis_stride == v.vis_stride, seed
        assert np.array_equal(b.depth_small, v.depth_small) and np.array_equal(b.mask_small, v.mask_small), seed


def _strip_views(cuts, merged):
    """Keyframes looking down +z at a strip of voxels 1 m away (x = voxel 0..39, y = 0..9), in a 64 x 16 image
    where voxel column i lands on pixel column ~ i + 2. Two objects meet between voxel columns 19 and 20; the
    views in ``merged`` hold both in one mask, the others part them there, and in every view a random cut at
    ``cuts[k]`` (a pixel column, or None) splits the mask it crosses."""
    from onlinepg_ti.io.frame import Intrinsics
    from onlinepg_ti.panoptic.output import KeyframeView

    K = Intrinsics(100 / 3, 100 / 3, 1.5, 0.5, 64, 16)
    out = []
    for k, cut in enumerate(cuts):
        mask = np.ones((16, 64), np.int32)
        if k not in merged:
            mask[:, 22:] = 2
        if cut is not None:
            mask[:, cut:] += 2
        out.append(KeyframeView(np.eye(4), K, 1, np.full((16, 64), 1.02, np.float32), mask))
    return out


def _strip():
    ijk = np.stack(np.meshgrid(np.arange(40), np.arange(10), [33], indexing="ij"), -1).reshape(-1, 3)
    order = np.argsort(pack_keys(ijk))
    return pack_keys(ijk)[order], ijk[order]


def test_consensus_split_parts_two_objects_the_views_keep_apart():
    """Two touching objects fused into one instance: five views of six part them at the same place, so the
    instance is split there; each half is one instance."""
    from onlinepg_ti.panoptic.output import consensus_split

    keys, ijk = _strip()
    T = np.zeros(len(keys), np.int64)
    T2, added = consensus_split(keys, T, np.ones(len(keys), bool), _strip_views([None] * 6, merged={0}), 0.03,
                                0.25, min_part=50)
    assert added == 1
    left, right = ijk[:, 0] <= 19, ijk[:, 0] >= 20
    assert len(np.unique(T2[left])) == 1 and len(np.unique(T2[right])) == 1 and T2[left][0] != T2[right][0]
    assert T2[left][0] == 0 or T2[right][0] == 0  # the larger part (here either) keeps the id


def test_consensus_split_keeps_an_object_cut_at_random():
    """One object whose masks are cut at a different place in half of the views (a segmenter's over-
    segmentation): no boundary is seen apart in most views, so it stays one instance; so does an object that
    too few views see."""
    from onlinepg_ti.panoptic.output import consensus_split

    keys, _ = _strip()
    T = np.zeros(len(keys), np.int64)
    seed = int(np.random.SeedSequence().entropy % 2**31)
    rng = np.random.default_rng(seed)
    cuts = [int(c) if k % 2 else None for k, c in enumerate(rng.integers(8, 38, 8))]
    views = _strip_views(cuts, merged=set(range(8)))  # every view holds the strip in one mask but for the cut
    T2, added = consensus_split(keys, T, np.ones(len(keys), bool), views, 0.03, 0.25, min_part=50)
    assert added == 0 and np.all(T2 == 0), (seed, cuts)
    # apart in both views that see it, but two views are too few to tell (min_views = 3)
    T3, added = consensus_split(keys, T, np.ones(len(keys), bool), _strip_views([None] * 2, merged=set()), 0.03,
                                0.25, min_part=50)
    assert added == 0 and np.all(T3 == 0)


def test_consensus_split_leaves_inactive_voxels_and_small_parts():
    from onlinepg_ti.panoptic.output import consensus_split

    keys, ijk = _strip()
    T = np.zeros(len(keys), np.int64)
    views = _strip_views([None] * 6, merged={0})
    # the right object inactive (e.g. a stuff class): nothing to part
    active = ijk[:, 0] <= 19
    T2, added = consensus_split(keys, T, active, views, 0.03, 0.25, min_part=50)
    assert added == 0 and np.array_equal(T2, T)
    # parts under min_part stay in the instance
    T3, added = consensus_split(keys, T, np.ones(len(keys), bool), views, 0.03, 0.25, min_part=250)
    assert added == 0 and np.all(T3 == 0)


def _linkage_by_definition(tog, both, weight, threshold, min_views, min_share=0.1):
    """consensus_linkage written as its docstring reads: every step rescans all pairs of live clusters."""
    from scipy.sparse.csgraph import connected_components

    K, B, _ = tog.shape
    tog, both = tog.copy(), both.copy()
    members = {b: [b] for b in range(B)}
    while len(members) > 1:
        best, pair = -1.0, None
        for i in sorted(members):
            for j in sorted(members):
                if i == j:
                    continue
                seen = both[:, i, j] > 0
                if seen.sum() >= min_views:
                    c = float(np.mean(tog[seen, i, j] / both[seen, i, j]))
                    if c > best:
                        best, pair = c, (i, j)
        if pair is None or best < threshold:
            break
        i, j = pair
        for a in (tog, both):
            a[:, i] += a[:, j]
            a[:, :, i] += a[:, :, j]
        members[i] += members.pop(j)
    label = np.empty(B, np.int64)
    for root, m in members.items():
        label[m] = root
    w = {r: weight[m].sum() for r, m in members.items()}
    ids = [r for r in sorted(members) if w[r] >= min_share * weight.sum()]
    weak = np.array([[(both[:, a, b] > 0).sum() < min_views and a != b for b in ids] for a in ids], bool)
    _, comp = connected_components(weak.reshape(len(ids), len(ids)), directed=False)
    lut = np.full(B, -1)
    lut[ids] = comp
    return lut[label]


def test_consensus_linkage_matches_its_definition():
    """The linkage updates only the merged cluster's consensus per step; a rescan of every pair gives the same
    parts (random mask histograms of a few blocks and views)."""
    from onlinepg_ti.panoptic.output import block_consensus, consensus_linkage

    seed = int(np.random.SeedSequence().entropy % 2**31)
    rng = np.random.default_rng(seed)
    for trial in range(40):
        B, K, n_mask = int(rng.integers(3, 25)), int(rng.integers(2, 7)), int(rng.integers(2, 5))
        hist = rng.integers(0, 6, (B, K, n_mask)) * (rng.random((B, K, 1)) > 0.2)
        tog, both = block_consensus(hist)
        weight = rng.integers(1, 50, B)
        for threshold in (0.1, 0.2, 0.5):
            got = consensus_linkage(tog, both, weight, threshold, 2)
            want = _linkage_by_definition(tog, both, weight, threshold, 2)
            # the same partition of the blocks (part numbers may be permuted)
            pairs = {(a, b) for a, b in zip(got[got >= 0], want[want >= 0])}
            assert np.array_equal(got < 0, want < 0), (seed, trial, threshold)
            assert len(pairs) == len({a for a, _ in pairs}) == len({b for _, b in pairs}), (seed, trial, threshold)


@pytest.mark.parametrize("cross, same, parts", [(0.0, 0.3, 2), (0.3, 0.0, 1), (0.4, 0.3, 2)])
def test_cross_class_merge_joins_touching_instances_of_two_classes_the_masks_hold_together(cross, same, parts):
    """Two touching instances whose voxels read as two classes meet in no same-class component, so step 5
    alone never joins them; ``cross`` joins them when the views' consensus (here 1/3) exceeds it."""
    from onlinepg_ti.panoptic.output import consensus_merge

    ijk = np.stack([np.arange(20), np.zeros(20, int), np.full(20, 33)], 1)
    keys = pack_keys(ijk)
    T = np.array([1] * 10 + [2] * 10)
    comp = np.array([0] * 10 + [1] * 10)  # a chair part and a sofa part: two same-class components
    T2, merged = consensus_merge(keys, comp, T, _views(["whole", "split", "split"]), 0.03, same, cross=cross,
                                 active=np.ones(20, bool))
    assert len(np.unique(T2)) == parts and merged == 2 - parts


def test_one_class_gives_each_instance_its_own_class():
    from onlinepg_ti.panoptic.output import one_class

    # instance 0: 10 chair + 3 sofa; instance 1: 6 table + 5 chair; instance 2 reads floor (stuff) with 3 chair
    sem = np.array([CHAIR] * 10 + [SOFA] * 3 + [TABLE] * 6 + [CHAIR] * 5 + [FLOOR] * 6 + [CHAIR] * 3 + [FLOOR] * 2)
    T = np.array([0] * 13 + [1] * 11 + [2] * 9 + [-1] * 2)
    F = E[sem].astype(np.float16)
    C = np.ones(len(sem), np.float32)
    T2, k, z = one_class(T, sem, F, C, E, np.array(STUFF))
    # the sofa voxels and the chair voxels in the table take their instance's feature and stay
    assert k.tolist() == list(range(10, 13)) + list(range(19, 24))
    assert np.argmax(z.astype(np.float32), axis=1).tolist() == [CHAIR] * 3 + [TABLE] * 5
    assert np.array_equal(T2[:24], T[:24]) and (T2[-2:] == -1).all() and (T2[24:30] == 2).all()
    # the chair in the floor instance is not made floor: it becomes an instance of its own
    assert len(np.unique(T2[30:33])) == 1 and T2[30] not in (0, 1, 2, -1)
    # the layer's result has one class per instance
    keys = pack_keys(np.stack([np.arange(len(sem)) + 5, np.full(len(sem), 5), np.full(len(sem), 5)], 1))
    out = complete_instances(keys, sem, T, F, C, E, STUFF, min_voxels=1, single_class=True)
    cls = np.argmax(out.F.astype(np.float32), axis=1)
    for i in np.unique(out.T[out.T >= 0]):
        assert len(np.unique(cls[out.T == i])) == 1, i


def test_instance_box_leaves_out_small_far_islands_and_keeps_every_large_piece():
    from onlinepg_ti.panoptic.output import BOX_PIECE_SHARE, instance_boxes

    vs = 0.05
    seed = int(np.random.SeedSequence().entropy % 2**31)
    rng = np.random.default_rng(seed)
    cube = np.stack(np.meshgrid(*[np.arange(10)] * 3, indexing="ij"), -1).reshape(-1, 3)  # 1000 voxels
    island = np.array([[60, 0, 0], [61, 0, 0]])  # 2 voxels, 3 m away: under a tenth of the cube
    half = cube[cube[:, 0] < 5] + [0, 40, 0]  # instance 1: two 500-voxel pieces 2 m apart, both kept
    ijk = np.concatenate([cube, island, cube[cube[:, 0] < 5], half, [[90, 90, 90]]])
    T = np.array([0] * 1002 + [1] * 1000 + [-1])
    p = rng.permutation(len(T))
    centers = (ijk[p] + 0.5) * vs
    ids, lo, hi = instance_boxes(centers, vs, T[p])
    assert ids.tolist() == [0, 1], seed
    assert np.allclose(lo[0], 0) and np.allclose(hi[0], 10 * vs), seed
    assert np.allclose(lo[1], 0) and np.allclose(hi[1], [5 * vs, 50 * vs, 10 * vs]), seed
    # an island of at least the share counts
    big = np.concatenate([cube, cube[:int(BOX_PIECE_SHARE * 1000)] + [60, 0, 0]])
    ids, lo, hi = instance_boxes((big + 0.5) * vs, vs, np.zeros(len(big), np.int64))
    assert np.isclose(hi[0, 0], 61 * vs), seed  # cube[:100] is its x = 0 face, moved to x = 60


def test_one_class_leaves_voxels_without_a_feature_alone():
    from onlinepg_ti.panoptic.output import one_class

    sem = np.array([CHAIR] * 5 + [-1] * 2)
    T = np.zeros(7, np.int64)
    F = E[np.maximum(sem, 0)].astype(np.float16)
    F[sem < 0] = 0
    T2, k, _ = one_class(T, sem, F, np.ones(7, np.float32), E, np.array(STUFF))
    assert len(k) == 0 and np.array_equal(T2, T)


def test_touching_pairs_match_brute_force():
    """_touching_pairs (which keeps, direction by direction, only the edges between instances) against every
    pair of voxels checked by hand, on fresh random grids."""
    import itertools

    from onlinepg_ti.panoptic.output import _touching_pairs

    seed = int(np.random.SeedSequence().entropy % 2**31)
    rng = np.random.default_rng(seed)
    for _ in range(5):
        cells = np.array(list(itertools.product(range(6), repeat=3)))
        coords = cells[rng.random(len(cells)) < 0.6]
        keys = pack_keys(coords)
        order = np.argsort(keys)
        keys, coords = keys[order], coords[order]
        n = len(keys)
        label = rng.integers(-1, 2, n)
        T = rng.integers(-1, 5, n)
        comp = rng.integers(-1, 3, n)
        want = {}
        for i in range(n):
            for j in range(i + 1, n):
                if (np.abs(coords[i] - coords[j]).max() == 1 and label[i] >= 0 and label[i] == label[j]
                        and T[i] >= 0 and T[j] >= 0 and T[i] != T[j]):
                    key = (min(T[i], T[j]), max(T[i], T[j]))
                    want[key] = want.get(key, False) or bool(comp[i] >= 0 and comp[i] == comp[j])
        pairs, inside = _touching_pairs(keys, label, T, comp)
        got = {tuple(p): bool(x) for p, x in zip(pairs.tolist(), inside)}
        assert got == want, f"seed {seed}"
        assert [tuple(p) for p in pairs.tolist()] == sorted(want), f"seed {seed}: pairs not sorted"
        assert _touching_pairs(keys, label, T)[1].all()
