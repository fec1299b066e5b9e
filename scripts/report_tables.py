"""Read the report's 17 x 17 appendix tables from its text (../shared/reference).

The text is read where it lies; nothing of it is copied into the repository.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

REPORT = Path(__file__).resolve().parent.parent.parent / "shared" / "reference" / \
    "000_b38161360388a92d.txt"

#: (object, quantity) -> caption of the table
CAPTIONS = {
    ("block", "mean_error_mm"): "Table A.4:", ("block", "max_quality"): "Table B.9:",
    ("block", "force_closure"): "Table B.8:", ("stone", "mean_error_mm"): "Table A.6:",
    ("stone", "max_quality"): "Table B.3:", ("stone", "force_closure"): "Table B.2:",
}


def _cell(text: str) -> float:
    text = text.strip()
    try:
        return float(text)
    except ValueError:
        return np.nan  # a dash: same view, not registered, or no grasp


def read_table(obj: str, quantity: str, path: Path = REPORT) -> np.ndarray | None:
    """The report's table as a (17, 17) array, NaN where it has a dash; None if unreadable."""
    if not path.exists():
        return None
    lines = path.read_text(encoding="utf-8").splitlines()
    cap = CAPTIONS[(obj, quantity)]
    end = next((i for i, ln in enumerate(lines) if ln.startswith(cap)), None)
    if end is None:
        return None
    rows: dict[int, list[float]] = {}
    i = end - 1
    while i >= 0 and not lines[i].startswith("Table ") and not lines[i].startswith("#"):
        i -= 1
    for ln in lines[i + 1:end]:
        parts = ln.split("\t")
        if parts and re.fullmatch(r"\d{1,2}", parts[0].strip()):
            rows.setdefault(int(parts[0]), []).extend(_cell(p) for p in parts[1:])
    out = np.full((17, 17), np.nan)
    for r, vals in rows.items():
        vals = [v for v in vals][:17]
        out[r - 1, :len(vals)] = vals
    return out
