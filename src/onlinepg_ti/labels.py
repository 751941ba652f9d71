"""Class vocabularies: ScanNet-20 (with NYU40 ids), and which classes are stuff."""
from __future__ import annotations

# ScanNet-20 in the benchmark's order, with their NYU40 ids.
SCANNET20 = [
    ("wall", 1), ("floor", 2), ("cabinet", 3), ("bed", 4), ("chair", 5), ("sofa", 6), ("table", 7),
    ("door", 8), ("window", 9), ("bookshelf", 10), ("picture", 11), ("counter", 12), ("desk", 14),
    ("curtain", 16), ("refrigerator", 24), ("shower curtain", 28), ("toilet", 33), ("sink", 34),
    ("bathtub", 36), ("otherfurniture", 39),
]
NYU40_TO_SCANNET20 = {nyu: i for i, (_, nyu) in enumerate(SCANNET20)}
STUFF_CLASSES = frozenset({"wall", "floor", "ceiling"})


def canonical_name(name: str) -> str:
    """Name used to match a label to a vocabulary entry: lower case, no spaces, underscores or dashes."""
    return "".join(ch for ch in name.lower() if ch.isalnum())


def is_stuff(name: str) -> bool:
    """Whether a class is scored as stuff (one segment per class) rather than as instances."""
    return canonical_name(name) in STUFF_CLASSES


def scannet20_labels() -> list:
    """labels.json entries for ScanNet-20."""
    return [{"id": i, "name": n, "stuff": n in STUFF_CLASSES} for i, (n, _) in enumerate(SCANNET20)]
