"""``nbv replay RUN_DIR [--rrd OUT] [--json]``: recompute a logged run and its recording.

The run directory holds the services' run logs (:mod:`common.runlog`): ``planner.log`` (the
request, the view sphere, the observations and decisions, the result) and the scans, from
``fusion.log`` or else ``scanner.log``. Logs written on several hosts are gathered into one
directory first. Replay runs the pure cores, exactly as the services do: every scan the run
took is fused in the order of the planner's requests (:func:`perceive`: registration, fusion,
patches, grasps), :meth:`Planner.observe` decides, and each recomputed decision is compared
with the logged one (view taken, accepted, next view); the final grasp with the logged result.
The recomputed messages are drawn by the recorder's own routing
(:class:`services.recorder.main.RecorderState`) into ``OUT`` (``RUN_DIR/replay.rrd``).

Exit 0 when every decision and the grasp agree, 1 when one differs, 2 on an unreadable log.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ReplayResult", "replay", "add_commands", "main", "GRASP_TOL"]

#: Two runs of the cores agree to ~1e-15 (summation order in numpy/open3d), not bit for bit.
GRASP_TOL = 1e-9


@dataclass
class ReplayResult:
    """What replaying a run log recomputed and how it compares with what was logged."""

    run_id: str
    result: object  # common.messages.RunResult, recomputed
    logged_result: object | None  # the RunResult the planner logged (None: run unfinished)
    views: list[int] = field(default_factory=list)
    mismatches: list[str] = field(default_factory=list)
    rrd: Path | None = None

    @property
    def same_grasp(self) -> bool:
        a, b = self.result.grasp, None if self.logged_result is None else self.logged_result.grasp
        if a is None or b is None:
            return a is None and b is None and self.logged_result is not None
        import numpy as np

        return bool(np.abs(a.p1 - b.p1).max() <= GRASP_TOL and np.abs(a.p2 - b.p2).max()
                    <= GRASP_TOL and abs(a.quality - b.quality) <= GRASP_TOL)

    @property
    def ok(self) -> bool:
        return not self.mismatches and self.same_grasp

    def as_dict(self) -> dict:
        g = self.result.grasp
        lg = None if self.logged_result is None else self.logged_result.grasp
        return {"run_id": self.run_id, "ok": self.ok, "views": self.views,
                "success": self.result.success, "reason": self.result.reason,
                "grasp": None if g is None else g.as_dict(),
                "logged_grasp": None if lg is None else lg.as_dict(),
                "same_grasp": self.same_grasp, "mismatches": self.mismatches,
                "rrd": None if self.rrd is None else str(self.rrd)}


def _records(run_dir: Path, service: str) -> list:
    from common.runlog import read_records

    path = run_dir / f"{service}.log"
    return read_records(path) if path.exists() else []


def _scans(run_dir: Path) -> dict:
    """``view key -> Scan``, the first logged scan of each view (fusion's, else scanner's)."""
    out: dict = {}
    for service in ("fusion", "scanner"):
        for rec in _records(run_dir, service):
            if rec.kind == "scan":
                s = rec.msgs["scan"]
                out.setdefault(int(s.view_id), s)
        if out:
            return out
    return out


def _compare(step: int, logged, row: int, report, decision, sphere) -> list[str]:
    """What differs between a logged observation and the recomputed one."""
    out = []
    if logged is None:
        return [f"step {step}: recomputed view {int(sphere.ids[row])}, but the log ends before"]
    if int(logged.data["row"]) != row:
        out.append(f"step {step}: expected view {int(sphere.ids[int(logged.data['row'])])} "
                   f"(logged), got {int(sphere.ids[row])}")
    if bool(logged.msgs["report"].accepted) != bool(report.accepted):
        out.append(f"step {step}: expected accepted={logged.msgs['report'].accepted} "
                   f"(logged), got {report.accepted}")
    if logged.data.get("next_row") != decision.next_row:
        out.append(f"step {step}: expected next row {logged.data.get('next_row')} (logged), "
                   f"got {decision.next_row}")
    return out


def _logged_gripper(observed: list) -> dict:
    """``{mu, min_width_m, max_width_m}`` the grasp service scored with, from the first logged
    grasp set that says (schema 3); ``{}`` when none does."""
    for rec in observed:
        gs = rec.msgs.get("grasps")
        if gs is not None and None not in (gs.mu, gs.min_width_m, gs.max_width_m):
            return {"mu": gs.mu, "min_width_m": gs.min_width_m, "max_width_m": gs.max_width_m}
    return {}


def replay(run_dir: str | Path, rrd: str | Path | None = None, perception=None,
           gripper_from_log: bool = True) -> ReplayResult:
    """Recompute the run logged in ``run_dir``; draw it into ``rrd`` (default
    ``run_dir/replay.rrd``; ``False`` for none).

    With ``gripper_from_log`` the grasp stage re-runs with the friction coefficient and span
    the grasp service used (the logged ``GraspSet``'s), whatever ``perception`` says.

    Raises
    ------
    FileNotFoundError
        ``run_dir`` holds no ``planner.log``.
    ValueError
        The log lacks the request or the view sphere, or the scan of a view its observations
        name. (A recomputation that chooses a view the run never scanned is a mismatch: the
        replay stops there, ``ok`` false.)
    """
    from common.keys import KeySpace
    from common.params import PerceptionParams
    from common.viewsphere import sphere_from_document
    from services.planner.loop import drive
    from services.planner.planner import Planner, make_strategy
    from services.planner.requests import initial_row, loop_params

    run_dir = Path(run_dir)
    if not (run_dir / "planner.log").exists():
        raise FileNotFoundError(f"expected a run directory holding planner.log, got {run_dir}")
    recs = _records(run_dir, "planner")
    by_kind: dict = {}
    for r in recs:
        by_kind.setdefault(r.kind, []).append(r)
    if "request" not in by_kind or "views" not in by_kind:
        raise ValueError(f"{run_dir / 'planner.log'}: expected request and views records, got "
                         f"{sorted(by_kind)}")
    req = by_kind["request"][0].msgs["request"]
    obj, sphere = sphere_from_document(by_kind["views"][0].data)
    observed = by_kind.get("observation", [])
    logged_result = by_kind["result"][-1].msgs["result"] if "result" in by_kind else None
    scans = _scans(run_dir)
    perception = perception or PerceptionParams()
    gripper = _logged_gripper(observed) if gripper_from_log else {}
    if gripper:
        import dataclasses

        perception = dataclasses.replace(
            perception, grasps=dataclasses.replace(perception.grasps, **gripper))
    loop = loop_params(req)
    planner = Planner(sphere, make_strategy(req.strategy, loop, seed=req.seed), loop,
                      run_id=req.run_id)
    out = ReplayResult(req.run_id, None, logged_result)
    draw = _Drawing(run_dir, rrd, req.run_id)
    keys, run_id = KeySpace(), req.run_id
    draw.handle(keys.run_request(), req)  # the request's fields as recording properties
    if draw.state is not None:
        draw.state.properties(run_id, perception=perception, loop=loop)

    def scan_of(row: int):
        view_id = int(sphere.ids[row])
        if view_id not in scans:
            if logged_result is None:
                return None  # the run was interrupted before this scan: replay what there is
            k = len(out.views)
            if k < len(observed) and int(observed[k].data["row"]) == row:
                raise ValueError(f"{run_dir}: expected a logged scan of view {view_id}, got "
                                 f"scans of views {sorted(scans)}")
            # the recomputed decisions left the logged run's views: a mismatch, not a broken log
            out.mismatches.append(f"step {k}: recomputed view {view_id}, which the logged run "
                                  f"never scanned (it scanned views {sorted(scans)}); replay "
                                  f"stops there")
            return None
        return scans[view_id]

    def on_step(scan, step, outcome, result) -> None:
        if draw.state is not None:
            draw.state.draw_step(run_id, obj, scan, step, outcome, result)
        k = len(out.views)
        out.mismatches += _compare(k, observed[k] if k < len(observed) else None, outcome.row,
                                   step.report, result.decision, sphere)
        out.views.append(int(sphere.ids[outcome.row]))

    drive(planner, initial_row(sphere, req), scan_of, perception, run_id, on_step)
    out.result = planner.result(obj)
    if len(observed) > len(out.views):
        out.mismatches.append(f"expected {len(observed)} views (logged), recomputed "
                              f"{len(out.views)}")
    draw.handle(keys.result(run_id), out.result)
    out.rrd = draw.close()
    return out


class _Drawing:
    """The recorder's routing into one ``.rrd`` (or nothing when ``rrd is False``)."""

    def __init__(self, run_dir: Path, rrd, run_id: str):
        self.path = None if rrd is False else Path(rrd or run_dir / "replay.rrd")
        self.state = self.run = None
        if self.path is None:
            return
        from common import rerun_log as rl
        from common.keys import KeySpace
        from services.recorder.main import RecorderState, RunRecording

        self.state = RecorderState(self.path.parent, KeySpace())
        rec = rl.open_recording(self.path, application_id="nbv", recording_id=run_id)
        self.run = RunRecording(run_id, self.path.resolve(), rec)
        self.state.runs[run_id] = self.run

    def handle(self, key: str, msg) -> None:
        if self.state is not None:
            self.state.handle(key, msg)

    def close(self) -> Path | None:
        if self.state is not None and not self.run.closed:
            self.state.close_all()
        return self.path


def _cmd(args: argparse.Namespace) -> int:
    from common.params_cli import perception_params_from_args

    p = perception_params_from_args(args)
    try:
        r = replay(args.run_dir, False if args.no_rrd else args.rrd, p,
                   gripper_from_log=args.mu is None)
    except FileNotFoundError as exc:
        print(f"nbv replay: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(r.as_dict()))
    else:
        import numpy as np

        g = r.result.grasp
        print(f"run {r.run_id}: views {r.views}; {r.result.reason}")
        print("grasp: none" if g is None else
              f"grasp: quality {g.quality:.6f}, p1 {np.round(1e3 * g.p1, 3).tolist()} mm, "
              f"p2 {np.round(1e3 * g.p2, 3).tolist()} mm")
        print("decisions and grasp agree with the log" if r.ok else
              "DIFFERS from the log: " + "; ".join(r.mismatches or ["final grasp"]))
        if r.rrd is not None:
            print(f"recording: {r.rrd}")
    return 0 if r.ok else 1


def add_commands(subparsers) -> None:
    """Register ``replay``."""
    p = subparsers.add_parser(
        "replay", help="recompute a logged run's decisions and regenerate its recording",
        description="Recompute the decisions of a run from its run log with the pure cores, "
                    "compare them with the logged ones, print the final grasp and write a "
                    "Rerun recording. Exit 0 if all agree, 1 if not, 2 on a bad log.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="<run-log root>/<run_id>")
    p.add_argument("--rrd", default=None, metavar="OUT",
                   help="recording to write (default RUN_DIR/replay.rrd)")
    p.add_argument("--no-rrd", action="store_true", help="write no recording")
    p.add_argument("--mu", type=float, default=None,
                   help="friction coefficient to replay with (default: the one the grasp "
                        "service ran with, from the logged grasp sets)")
    from common.params_cli import add_perception_args
    add_perception_args(p, mu=False)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="nbv")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    add_commands(sub)
    args = parser.parse_args(["replay", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"nbv replay: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
