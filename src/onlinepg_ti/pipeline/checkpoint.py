"""``checkpoint.npz``: a run's whole state as the dict of its stages' states (``Session.state_dict``), keyed
``<stage>/<key>``, with the settings it must be resumed with; written atomically."""
from __future__ import annotations

from pathlib import Path
from typing import Dict

import numpy as np
import yaml

from ..config import Config
from ..errors import DataError
from ..io.outputs import write_npz

CHECKPOINT = "checkpoint.npz"


def config_text(cfg: Config) -> str:
    """The settings a checkpoint must be resumed with: all but ``input.bad_priors``, which decides only what
    the keyframe a run stopped at does on resume (``--set input.bad_priors=skip`` continues past it)."""
    d = cfg.to_dict()
    d["input"] = {k: v for k, v in d["input"].items() if k != "bad_priors"}
    return yaml.safe_dump(d, sort_keys=True)


def nest(prefix: str, d: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
    return {f"{prefix}/{k}": v for k, v in d.items()}


def part(d: Dict[str, np.ndarray], prefix: str) -> Dict[str, np.ndarray]:
    """The entries of ``nest(prefix, ...)``, unprefixed."""
    n = len(prefix) + 1
    return {k[n:]: v for k, v in d.items() if k.startswith(prefix + "/")}


def write_checkpoint(path: Path, cfg: Config, state: Dict[str, np.ndarray]) -> None:
    write_npz(path, **state, config=np.array(config_text(cfg)))


def read_checkpoint(path: Path, cfg: Config) -> Dict[str, np.ndarray]:
    """The state in ``path``; a clear error if it cannot be read or was written with other settings."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as exc:
        raise DataError(path, f"checkpoint could not be read ({exc}); delete it to start again") from None
    if str(d["config"]) != config_text(cfg):
        raise DataError(path, "checkpoint was written with another configuration; resume with the same "
                              "--config/--set options, or delete it to start again")
    return d
