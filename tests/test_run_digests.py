"""A run's outputs bit for bit against digests recorded at an earlier commit (``tools/run_digests.py``): a
change of structure (the pipeline as a session of stages) must not move one bit of the grids, the Gaussian
map, the instances or the metrics. Float sums may differ in their last bit on another CPU or package set, so
the comparison runs where the digests were made (their fingerprint) and is skipped, saying so, elsewhere."""
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))


def test_run_outputs_match_the_recorded_digests(tmp_path):
    import run_digests as rd

    rec = json.loads((ROOT / "tests" / "run_digests.json").read_text())
    here = rd.fingerprint()
    if here != rec["fingerprint"]:
        pytest.skip(f"digests recorded on {rec['fingerprint']}, this is {here}: rerun tools/run_digests.py at "
                    f"commit {rec['commit'][:10]} here to compare")
    got = rd.run_once(rd.render_scene(tmp_path / "scene"), tmp_path / "run")
    assert set(got) == set(rec["digests"])
    moved = sorted(k for k in got if got[k] != rec["digests"][k])
    assert not moved, f"outputs differ from commit {rec['commit'][:10]}: {moved}"
