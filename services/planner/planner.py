"""The grasp-finding decision logic (report section 1.2), as a pure state machine.

The :class:`Planner` never touches a sensor or a network: it is told what each
scan produced (registration report, patch normals, ranked grasps) and answers
with the next view or a stop. The in-process loop (:mod:`services.planner.loop`)
and the planner service feed it the same messages, so both take the same views.

Overlap prediction (``predict_overlap``, on by default): the report re-voted
when a chosen view failed to register, which for a real robot means a wasted
scan. Before choosing, the planner predicts each cell's overlap with the model
as the points of the patches that face it (normal . d >= cos 75 deg, the
sensor's grazing limit) and does not choose cells predicted below
``min_predicted_overlap`` points for this round (they stay candidates later).
A scan that still fails to register is excluded and re-voted, as in the report.
Every scan taken counts as a view, accepted or not: it is the robot's cost.

Earlier grasps (``earlier_grasps``): the best Q can fall as views are added
(the partial cloud's centroid moves; greedy patch finding depends on point
order). The default ``"rescore"`` keeps the best grasp found so far as a
candidate but re-scores it against the *current* cloud (Qf is a property of the
two contacts; Qd is recomputed with the current centroid and radius), so a grasp
is never lost to patch-order luck yet is always judged with the best estimate
of the centre of mass. ``"drop"`` is the report's behaviour (only the current
cloud's grasps count); ``"keep"`` trusts old scores as they were.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from common import messages as m
from common.params import GRAVITY_M_S2, LoopParams, VoteParams
from common.viewsphere import ViewSphere
from services.planner.voting import vote

__all__ = ["Planner", "Decision", "ScanOutcome", "PlannerStep", "make_strategy", "STRATEGIES"]


@dataclass(frozen=True)
class ScanOutcome:
    """What one scan produced, as the planner takes it: the same messages in process (built
    by :func:`services.perception.pipeline.perceive_messages`) and over Zenoh (from fusion and
    the grasp service).

    Attributes
    ----------
    row : int
        Row of the scanned view on the planner's sphere.
    report : RegistrationReport
    patches : Patches or None
        The new fused cloud's patches (``None`` when the scan was not accepted).
    grasps : GraspSet or None
        Its ranked grasps (``None`` when the scan was not accepted).
    cloud : FusedCloud or None
        The fused cloud after the scan (anything with ``points`` (n, 3) and ``view_dirs``
        (n, 3): a ``FusedCloud`` over Zenoh, the ``FusionState`` in process); ``None`` when
        not accepted. Only strategies with an ``observe`` hook use it (``ig``, ``antipodal``).
    """

    row: int
    report: m.RegistrationReport
    patches: m.Patches | None = None
    grasps: m.GraspSet | None = None
    cloud: object | None = None


@dataclass(frozen=True)
class PlannerStep:
    """The planner's answer to one :class:`ScanOutcome`: the decision, and whether the best
    grasp improved on the last one reported (then publish ``best``)."""

    decision: Decision
    improved: bool
    best: m.Grasp | None


@dataclass(frozen=True)
class Decision:
    """The planner's answer after one scan."""

    next_row: int | None
    stop: bool
    success: bool
    reason: str
    message: m.ViewDecision | None


def _axis_distance(p1, p2, c) -> float:
    axis = p2 - p1
    n = np.linalg.norm(axis)
    if n == 0:
        return float(np.linalg.norm(c - p1))
    return float(np.linalg.norm(np.cross(axis, p1 - c)) / n)


def rescore(grasp: m.Grasp, centroid: np.ndarray, max_radius: float) -> m.Grasp:
    """Re-score a grasp's Qd (report eq. 5.2, 5.4) against a new centroid and radius."""
    if max_radius <= 0:
        return grasp
    qd = (max_radius - _axis_distance(grasp.p1, grasp.p2, centroid)) / max_radius
    return dataclasses.replace(grasp, q_distance=float(qd),
                               quality=float((grasp.q_friction + qd) / 2.0))


def weight_ratio(grasps: m.GraspSet | None) -> float | None:
    """The object's estimated weight per pad force, ``W_est / G``, of a grasp set (``None``
    when the set does not carry the estimate: no executable search)."""
    if grasps is None or grasps.mass_kg is None or not grasps.grip_force_n:
        return None
    return float(grasps.mass_kg) * GRAVITY_M_S2 / float(grasps.grip_force_n)


def holds_weight(grasp: m.Grasp, ratio: float | None, safety: float) -> bool:
    """The weight rule (``LoopParams.weight_safety``): ``q_gravity_design >= safety * W/G``.

    True when the rule is off (``safety == 0``) or the set carries no weight estimate
    (``ratio is None``); False for a grasp without ``q_gravity_design``.
    """
    if safety <= 0 or ratio is None:
        return True
    return grasp.q_gravity_design is not None and grasp.q_gravity_design >= safety * ratio


def meets_criterion(grasp: m.Grasp | None, grasps: m.GraspSet | None,
                    loop: LoopParams) -> bool:
    """The stop test of the loop: the measure reaches the threshold and, for the executable
    criterion, the grasp holds the estimated weight of ``grasps``' cloud with the margin."""
    if grasp is None or _value(grasp, loop.measure) < loop.threshold:
        return False
    return not loop.weight_rule or holds_weight(grasp, weight_ratio(grasps), loop.weight_safety)


def best_so_far(previous: m.Grasp | None, grasps: m.GraspSet | None,
                earlier_grasps: str, measure: str = "quality",
                weight_safety: float = 0.0) -> m.Grasp | None:
    """The best grasp after one more scan, by ``measure`` (a ``Grasp`` field).

    For the report's ``"quality"``: the new cloud's best and (unless ``"drop"``) the previous
    best, re-scored against the new cloud for ``"rescore"``. For ``"q_gravity"`` (executable
    grasps) only the new cloud's grasps count: a grasp found executable on an earlier, smaller
    cloud may collide with what the new scan revealed, and the grasp stage re-checks every
    grasp on the whole fused cloud each time; with ``weight_safety > 0`` the best of those
    that hold the set's estimated weight (:func:`holds_weight`), else the best.
    """
    cands = []
    if grasps is not None and measure != "quality" and not grasps.executable_searched:
        raise ValueError(f"grasps: expected a grasp set with executable grasps (a run judged "
                         f"by {measure} needs the grasp stage's executable search: nbv serve "
                         f"grasp without --no-executable), got one without")
    ranked = None if grasps is None else (grasps.grasps if measure == "quality"
                                          else grasps.executable)
    if ranked:
        if measure != "quality" and weight_safety > 0:
            ratio = weight_ratio(grasps)
            ok = [g for g in ranked if holds_weight(g, ratio, weight_safety)]
            cands.append(max(ok, key=lambda g: _value(g, measure)) if ok else ranked[0])
        else:
            cands.append(ranked[0])
    if previous is not None and earlier_grasps != "drop" and measure == "quality":
        cands.append(rescore(previous, grasps.centroid, grasps.max_radius_m)
                     if earlier_grasps == "rescore" and grasps is not None else previous)
    return max(cands, key=lambda g: _value(g, measure)) if cands else None


def _value(grasp: m.Grasp, measure: str) -> float:
    value = getattr(grasp, measure)
    if value is None:
        raise ValueError(f"grasp: expected a {measure} (the grasp service must run the "
                         f"executable search for this criterion: --executable), got none")
    return float(value)


class SeedStrategy:
    """The report's vote (chapter 6)."""

    name = "seed"

    def __init__(self, params: VoteParams):
        self.params = params

    def choose(self, normals, sphere: ViewSphere, seen, excluded, feasible=None):
        return vote(normals, sphere.directions, seen, excluded, self.params, feasible)


class RandomStrategy:
    """A uniformly random unvisited view (seeded)."""

    name = "random"

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def choose(self, normals, sphere: ViewSphere, seen, excluded, feasible=None):
        from services.planner.voting import VoteResult

        cand = np.ones(len(sphere), dtype=bool)
        cand[list(seen)] = False
        cand[list(excluded)] = False
        if feasible is not None and (cand & feasible).any():
            cand &= feasible
        z = np.zeros(len(sphere))
        if not cand.any():
            return VoteResult(z, z, cand, None, 0.0, 0, "no unseen view left")
        chosen = int(self.rng.choice(np.flatnonzero(cand)))
        return VoteResult(z, z, cand, chosen, 0.0, 0, "random choice")


class FixedStrategy:
    """Replay a given sequence of view rows (used by the oracle and by ``nbv grasp``)."""

    name = "fixed"

    def __init__(self, rows):
        self.rows = list(rows)

    def choose(self, normals, sphere: ViewSphere, seen, excluded, feasible=None):
        from services.planner.voting import VoteResult

        cand = np.ones(len(sphere), dtype=bool)
        z = np.zeros(len(sphere))
        tried = set(seen) | set(excluded)
        for r in self.rows:
            if r not in tried:
                return VoteResult(z, z, cand, int(r), 0.0, 0, "fixed sequence")
        return VoteResult(z, z, cand, None, 0.0, 0, "fixed sequence exhausted")


STRATEGIES = ("seed", "random", "oracle", "ig", "antipodal")


def make_strategy(name: str, params: LoopParams, seed: int = 0):
    """A strategy by name. ``antipodal`` takes the friction coefficient and the gripper span
    from each scan's ``GraspSet`` (the grasp stage's ``GraspParams``), not from here."""
    from services.planner.strategies import MODEL_STRATEGIES, make_model_strategy

    if name == "seed":
        return SeedStrategy(params.vote)
    if name == "random":
        return RandomStrategy(seed)
    if name in MODEL_STRATEGIES:
        return make_model_strategy(name, params, seed)
    raise ValueError(f"strategy: expected one of seed, random, {', '.join(MODEL_STRATEGIES)} "
                     f"(oracle is a search: services.planner.oracle), got {name!r}")


class Planner:
    """Decide the next view from what each scan produced.

    Parameters
    ----------
    sphere : ViewSphere
        The views the scanner offers.
    strategy : object with ``choose(normals, sphere, seen, excluded) -> VoteResult``
    params : LoopParams
    run_id : str
    """

    def __init__(self, sphere: ViewSphere, strategy, params: LoopParams, run_id: str = ""):
        self.sphere = sphere
        self.strategy = strategy
        self.params = params
        self.run_id = run_id
        self.seen: list[int] = []
        self.excluded: list[int] = []
        self.attempts: list[dict] = []
        self.quality_after: list[float] = []
        self.best: m.Grasp | None = None
        #: The best grasp last reported as an improvement (:meth:`step`).
        self.reported: m.Grasp | None = None
        self.last_normals = np.zeros((0, 3))
        self.last_sizes = np.zeros(0)
        self.n_steps = 0
        self.finished: Decision | None = None
        #: Planning time per decision (strategy observe + choose), ms; not in any message.
        self.decision_ms: list[float] = []
        #: Force-closure grasps on the last accepted cloud (for a clear "no executable grasp").
        self.last_force_closure = 0
        #: The last accepted cloud's grasp set (its weight estimate: the weight rule).
        self.last_grasps: m.GraspSet | None = None
        #: The last cloud whose executable grasps the weight rule refused (all of them), and
        #: the best of them (for a "no executable grasp" that names the weight).
        self.weight_refused: tuple[m.GraspSet, m.Grasp] | None = None

    # -- bookkeeping ---------------------------------------------------------------
    def view_dict(self, row: int) -> dict:
        return {"id": int(self.sphere.ids[row]),
                "azimuth_deg": float(self.sphere.azimuth_deg[row]),
                "elevation_deg": float(self.sphere.elevation_deg[row])}

    def request(self, row: int, obj: str, seed: int = 0) -> m.ScanRequest:
        v = self.view_dict(row)
        return m.ScanRequest(run_id=self.run_id, object=obj, view_id=v["id"],
                             azimuth_deg=v["azimuth_deg"], elevation_deg=v["elevation_deg"],
                             seed=seed, request_id=f"{self.run_id}:{self.n_steps}")

    # -- the decision ------------------------------------------------------------
    def step(self, outcome: ScanOutcome) -> PlannerStep:
        """The one step of the search: take what a scan produced, decide, and say whether
        the best grasp improved. The in-process loop, the planner service (and its resume
        from a run log) and ``nbv replay`` all call this."""
        p = outcome.patches
        decision = self.observe(outcome.row, outcome.report, None if p is None else p.normals,
                                outcome.grasps, None if p is None else p.n_points,
                                cloud=outcome.cloud,
                                patch_centres=None if p is None else p.centres)
        improved = self.best is not None and (self.reported is None
                                              or _value(self.best, self.params.measure)
                                              > _value(self.reported, self.params.measure))
        if improved:
            self.reported = self.best
        return PlannerStep(decision, improved, self.best)

    def observe(self, row: int, report: m.RegistrationReport, normals: np.ndarray | None,
                grasps: m.GraspSet | None, patch_points: np.ndarray | None = None,
                cloud=None, patch_centres: np.ndarray | None = None) -> Decision:
        """Take the outcome of scanning view ``row`` and decide what to do next.

        ``normals`` (k, 3) and ``patch_points`` (k,) are the patches' unit normals and
        point counts (``Patches.normals``, ``Patches.n_points``) of the new fused cloud.
        ``cloud`` (``points`` (n, 3), ``view_dirs`` (n, 3)) and ``patch_centres`` (k, 3) go
        to strategies with an ``observe`` hook (:mod:`services.planner.strategies`).
        """
        if self.finished is not None:
            raise RuntimeError("planner: observe() called after the run ended")
        t_decide = time.perf_counter()
        self.n_steps += 1
        if hasattr(self.strategy, "observe"):
            from services.planner.strategies import Observation

            if report.accepted and cloud is None:
                raise ValueError(f"planner: strategy {getattr(self.strategy, 'name', '?')!r} "
                                 f"needs the fused cloud of every accepted scan; expected "
                                 f"cloud= (points, view_dirs), got None")
            ok = bool(report.accepted)
            self.strategy.observe(Observation(
                row=int(row), accepted=ok,
                direction=np.asarray(report.T_world_sensor, np.float64)[:3, 2] if ok else None,
                points=cloud.points if ok else None, view_dirs=cloud.view_dirs if ok else None,
                patch_centres=patch_centres if ok else None,
                patch_normals=normals if ok else None,
                patch_points=patch_points if ok else None,
                mu=None if not ok or grasps is None else grasps.mu,
                max_width_m=None if not ok or grasps is None else grasps.max_width_m))
        record = {**self.view_dict(row), "accepted": bool(report.accepted),
                  "rule": report.rule, "reason": report.reason}
        if report.accepted:
            self.seen.append(row)
            self.last_normals = (np.zeros((0, 3)) if normals is None
                                 else np.asarray(normals, dtype=np.float64))
            self.last_sizes = (np.ones(self.last_normals.shape[0]) if patch_points is None
                               else np.asarray(patch_points, dtype=np.float64))
            self.last_force_closure = 0 if grasps is None else int(grasps.force_closure)
            self.last_grasps = grasps
            self.best = best_so_far(self.best, grasps, self.params.earlier_grasps,
                                    self.params.measure,
                                    self.params.weight_safety if self.params.weight_rule
                                    else 0.0)
            if (self.best is not None and self.params.weight_rule
                    and not holds_weight(self.best, weight_ratio(grasps),
                                         self.params.weight_safety)):
                self.weight_refused = (grasps, self.best)
            record["patches"] = int(self.last_normals.shape[0])
        else:
            self.excluded.append(row)
        q = 0.0 if self.best is None else _value(self.best, self.params.measure)
        record["best_quality"] = q
        self.quality_after.append(q)
        self.attempts.append(record)

        if meets_criterion(self.best, self.last_grasps, self.params):
            name = "grasp quality" if self.params.measure == "quality" else self.params.measure
            return self._finish(True, f"{name} {q:.3f} >= {self.params.threshold}"
                                      + self._weight_text())
        if len(self.attempts) >= self.params.max_views:
            return self._finish(False, f"no grasp within {self.params.max_views} views "
                                       f"({self._best_text(q)})")
        result = self.strategy.choose(self.last_normals, self.sphere, self.seen, self.excluded,
                                      self._feasible())
        self.decision_ms.append(1e3 * (time.perf_counter() - t_decide))
        decision = m.ViewDecision(
            run_id=self.run_id, step=self.n_steps, cell_ids=self.sphere.ids.astype(np.int64),
            votes=np.asarray(result.votes, np.float64),
            scores=np.asarray(result.scores, np.float64),
            seen=[int(self.sphere.ids[r]) for r in self.seen],
            excluded=[int(self.sphere.ids[r]) for r in self.excluded],
            chosen_id=None if result.chosen is None else int(self.sphere.ids[result.chosen]),
            chosen_azimuth_deg=None if result.chosen is None
            else float(self.sphere.azimuth_deg[result.chosen]),
            chosen_elevation_deg=None if result.chosen is None
            else float(self.sphere.elevation_deg[result.chosen]),
            total_votes=float(result.total), reason=result.reason,
            cell_directions=self.sphere.directions, stamp=m.now())
        record["votes_chosen"] = (None if result.chosen is None
                                  else float(result.scores[result.chosen]))
        record["votes_total"] = float(result.total)
        if result.chosen is None:
            return self._finish(False, f"no grasp: {result.reason} after {len(self.attempts)} "
                                       f"views ({self._best_text(q)})", decision)
        return Decision(int(result.chosen), False, False, result.reason, decision)

    def _best_text(self, q: float) -> str:
        """The best so far for a run that ends without a grasp, in the criterion's terms."""
        if self.params.measure == "quality":
            return f"best quality {q:.3f}"
        if self.best is None and self.last_force_closure > 0:
            text = (f"no executable grasp for this gripper: {self.last_force_closure} "
                    f"force-closure grasps on the last cloud, none it can execute")
            if self.weight_refused is not None:
                gs, g = self.weight_refused
                text += (f"; those of an earlier cloud ({gs.n_views} views) did not hold the "
                         f"estimated weight: {self._refusal_text(gs, g)}")
            return text
        if (self.best is not None and self.params.weight_rule
                and not holds_weight(self.best, weight_ratio(self.last_grasps),
                                     self.params.weight_safety)):
            return (f"no executable grasp for this gripper holds the estimated weight: "
                    f"{self._refusal_text(self.last_grasps, self.best)} (best "
                    f"{self.params.measure} {q:.3f})")
        return f"best {self.params.measure} {q:.3f}"

    def _refusal_text(self, gs: m.GraspSet, best: m.Grasp) -> str:
        """What the weight rule asked of a grasp set's grasps, and the best they gave."""
        s, ratio = self.params.weight_safety, weight_ratio(gs)
        best_d = max(float(g.q_gravity_design or 0.0) for g in gs.executable)
        return (f"{1e3 * gs.mass_kg:.0f} g (W/G {ratio:.2f} at {gs.grip_force_n:g} N a pad) "
                f"needs q_gravity at mu {gs.design_mu:g} >= {s:g} x {ratio:.2f} = "
                f"{s * ratio:.2f}, best {best_d:.2f} of {len(gs.executable)} executable "
                f"grasps on the {'last ' if gs is self.last_grasps else ''}cloud")

    def _weight_text(self) -> str:
        """The weight rule's part of a success reason (empty when the rule is off)."""
        ratio = weight_ratio(self.last_grasps)
        if not self.params.weight_rule or ratio is None or self.best is None:
            return ""
        gs, s = self.last_grasps, self.params.weight_safety
        return (f", q_gravity at mu {gs.design_mu:g} {self.best.q_gravity_design:.3f} >= "
                f"{s:g} x W/G {ratio:.3f} (estimated {1e3 * gs.mass_kg:.0f} g, "
                f"{gs.grip_force_n:g} N a pad)")

    def _feasible(self) -> np.ndarray | None:
        """Cells predicted to overlap the model enough to register (None: no prediction)."""
        if not self.params.predict_overlap or self.last_normals.shape[0] == 0:
            return None
        facing = (self.sphere.directions @ self.last_normals.T) >= self.params.facing_cos
        overlap = facing @ self.last_sizes
        ok = overlap >= self.params.min_predicted_overlap
        cand = np.ones(len(self.sphere), dtype=bool)
        cand[self.seen] = False
        cand[self.excluded] = False
        # If no candidate is predicted to register, predict nothing rather than stop.
        return ok if (ok & cand).any() else None

    def _finish(self, success: bool, reason: str, message=None) -> Decision:
        self.finished = Decision(None, True, success, reason, message)
        return self.finished

    def result(self, obj: str) -> m.RunResult:
        d = self.finished
        return m.RunResult(run_id=self.run_id, object=obj, success=bool(d and d.success),
                           reason=d.reason if d else "unfinished", views=list(self.attempts),
                           quality_after=list(self.quality_after),
                           grasp=self.best,
                           stamp=m.now())
