"""scripts/bench_hop.py: the hop floor of docs/deploy.md ("Eighth look") runs on real zenoh
processes on loopback and leaves none behind."""

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_bench_hop_times_a_round_trip_through_a_router_and_cleans_up():
    out = subprocess.run([sys.executable, "scripts/bench_hop.py", "--repeats", "5",
                          "--sizes", "200", "300000"], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 2
    for line, size in zip(lines, ("200", "300000"), strict=True):
        m = re.match(rf"\s*{size} B: round trip median ([\d.]+) ms, p90 ([\d.]+) ms \(5 runs\)",
                     line)
        assert m, line
        assert 0 < float(m.group(1)) <= float(m.group(2))
    left = subprocess.run(["pgrep", "-f", "bench_hop.py --serve"], capture_output=True,
                          text=True)
    assert left.stdout.strip() == ""
