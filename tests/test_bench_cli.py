"""``nbv bench --json`` prints the stage figures the issue names (small sizes, no timings)."""

from __future__ import annotations

import json

from services.cli import main as nbv


def test_bench_json_fields(capsys):
    assert nbv(["bench", "--sizes", "1500", "4000", "--repeats", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["sizes"]) == 2
    for row in doc["sizes"]:
        for key in ("points", "registration_ms", "fusion_ms", "patches_ms", "grasps_ms"):
            assert row[key] >= 0
        assert row["force_closure"] > 0  # the box has opposed faces: grasps are really scored
    assert doc["sizes"][1]["points"] > doc["sizes"][0]["points"]
    assert "scaling" in doc["sizes"][1]
