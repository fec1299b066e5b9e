"""Where the real data lives: ``$NBV_DATA_DIR``, else ``<repo>/../shared/data``.

The data is not ours to redistribute, so it is never copied into the repository.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["data_dir", "require_data", "DATA_ENV"]

DATA_ENV = "NBV_DATA_DIR"


def data_dir() -> Path:
    """The data root (may not exist)."""
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env).expanduser()
    return Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def require_data(*parts: str) -> Path:
    """Path below the data root, or ``FileNotFoundError`` naming the variable to set."""
    path = data_dir().joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(
            f"expected real data at {path}; set {DATA_ENV} to the folder holding "
            f"stanford-bunny-scans/, stanford-bunny-mesh/ and ycb-meshes/")
    return path
