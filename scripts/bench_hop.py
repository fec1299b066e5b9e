"""The floor under every hop of the services' path (docs/deploy.md, "Transport cost"): the
round trip of one message between two client processes through a router on loopback, the
way the services exchange them (a subscriber's FIFO channel read by a Python thread, the
reply published from that thread), with nothing else running.

    .venv/bin/python scripts/bench_hop.py [--repeats 300] [--sizes 200 10000 300000]

Three processes: a router, an echo client (subscribes ``bench/ping``, publishes each payload
back on ``bench/pong``) and this one (publishes, waits for the echo). Prints the median and
the 90th percentile of the round trip per payload size; one hop is about half of it.
Sessions are opened as everywhere in the project (``common.zenoh_config.make_config``:
multicast scouting off, explicit ``tcp/127.0.0.1`` endpoints).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def _serve(role: str, endpoint: str) -> None:
    import zenoh

    from common.zenoh_config import make_config

    if role == "router":
        with zenoh.open(make_config(mode="router", listen=[endpoint])):
            sys.stdout.write("ready\n")
            sys.stdout.flush()
            sys.stdin.read()  # until the parent closes our stdin
        return
    with zenoh.open(make_config(mode="client", connect=[endpoint])) as session:
        pub = session.declare_publisher("bench/pong")
        sub = session.declare_subscriber("bench/ping", zenoh.handlers.FifoChannel(64))
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        while True:
            sample = sub.recv()
            data = sample.payload.to_bytes()
            if data == b"stop":
                return
            pub.put(data)


def _start(role: str, endpoint: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, __file__, "--serve", role, endpoint],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    if p.stdout.readline().strip() != "ready":
        raise RuntimeError(f"bench_hop: the {role} process did not start")
    return p


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 10_000, 300_000])
    ap.add_argument("--serve", nargs=2, metavar=("ROLE", "ENDPOINT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve:
        _serve(*args.serve)
        return 0
    import numpy as np
    import zenoh

    from common.zenoh_config import make_config
    from services.runtime.stack import _free_endpoint

    endpoint = _free_endpoint()
    router = _start("router", endpoint)
    echo = _start("echo", endpoint)
    try:
        with zenoh.open(make_config(mode="client", connect=[endpoint])) as session:
            pub = session.declare_publisher("bench/ping")
            sub = session.declare_subscriber("bench/pong", zenoh.handlers.FifoChannel(64))
            time.sleep(0.5)  # the echo's subscription reaches the router
            for size in args.sizes:
                data = bytes(size)
                rtt = []
                for _ in range(args.repeats + 20):
                    t = time.perf_counter()
                    pub.put(data)
                    sub.recv()
                    rtt.append(time.perf_counter() - t)
                ms = 1e3 * np.array(rtt[20:])  # the first ones warm the links up
                print(f"{size:>8d} B: round trip median {np.median(ms):.3f} ms, "
                      f"p90 {np.percentile(ms, 90):.3f} ms ({args.repeats} runs)")
            pub.put(b"stop")
    finally:
        router.stdin.close()  # the router exits when its stdin closes
        for p in (echo, router):  # the echo exits on "stop"; a failed run kills it
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
