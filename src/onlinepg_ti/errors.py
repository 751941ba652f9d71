"""Error types that the CLI turns into one clear line instead of a traceback."""
from __future__ import annotations

import os
from typing import Optional


class OnlinePGError(Exception):
    """Base class: anything the user can fix (bad input, bad config, missing backend)."""


class ConfigError(OnlinePGError):
    """A config file or ``--set`` override is wrong."""


class BackendError(OnlinePGError):
    """A requested Taichi arch is not available here."""


class DataError(OnlinePGError):
    """An input file is missing, truncated or malformed. Always names the file."""

    def __init__(self, path: Optional[os.PathLike | str], problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)
