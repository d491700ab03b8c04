"""The cycle's decisions, as one object: plan, update, should-stop and restore, from measurements.

The loop (docs/method.md, the planner and the online update):
    measure x_k -> compare with the twin's prediction -> RLS update of B when a trigger fires ->
    stop if max |x_k - r| < tolerance or k = max cycles -> plan with the MPC from z_k = lift(x_k)
    -> run only the first toolpath (receding horizon)

No bus, no threads, no clock but the solver's own timing: the runtime sequences the devices around
a `FormingController`, `cellrt replay` feeds one the logged measurements, and the cycle benchmark
drives one with the surrogate's markers. So "replay makes the same decisions" holds by
construction: there is one implementation of every decision.

Planning is cold (no warm start): a plan then depends only on the state and B, never on solver
history, so a replayed or resumed job makes the same decision (warm starting saves < 1 ms).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cellrt import approach, finish, gain
from cellrt import messages as m
from cellrt import threshold as thr
from cellrt.errors import BadInput
from cellrt.planning import CondensedMpc, MpcLimits, MpcResult, MpcWeights
from cellrt.safety import toolpath_problem
from cellrt.twin import chebyshev, dead_zone
from cellrt.twin.lift import Twin
from cellrt.twin.rls import Decision, Rls, RlsConfig, decide

SCALE_ITERATIONS = 4  # solves of the bound-scale fixed point (cellrt/cycle/controller.py, solve)
SCALE_TOLERANCE = 0.01
LOCAL_ITERATIONS = 6  # linearisations of the local input map per plan (cellrt/cycle/controller.py, solve_local)


def make_mpc(plan: Any, twin: Twin) -> CondensedMpc:
    """The plan's [mpc] and [envelope] as the condensed MPC on this twin."""
    mp, env = plan.mpc, plan.envelope
    # Q = diag(q_lifted for the observables, q_reduced for the PCA states), Q_N = terminal_scale Q.
    q = np.concatenate([np.full(twin.d_z - len(mp.q_reduced), mp.q_lifted), np.asarray(mp.q_reduced, dtype=float)])
    weights = MpcWeights(q=q, qn=mp.terminal_scale * q, r=np.full(twin.p, mp.r))
    limits = MpcLimits(
        z_min_mm=env.z_min_mm,
        z_max_mm=env.z_max_mm,
        coeff_min_mm=np.asarray(mp.coeff_min_mm),
        coeff_max_mm=np.asarray(mp.coeff_max_mm),
        end_margin_mm=mp.end_margin_mm,
        max_change_mm=mp.max_change_mm,
    )
    return CondensedMpc(twin.A, twin.B, horizon=mp.horizon, limits=limits, weights=weights, u_scale=twin.u_scale,
                        solver=mp.solver)


def input_threshold_mm(twin: Twin) -> float:
    """The forming threshold the twin's inputs were trained beyond (0: the raw toolpath)."""
    return dead_zone.InputModel.of(twin.header).threshold_mm


def check_twin_fits(plan: Any, twin: Twin, where: str) -> None:
    """The twin fits the cell and the plan: BadInput (naming `where`) if not."""
    if twin.n_x != m.N_TRACKERS:
        raise BadInput(where, f"twin has {twin.n_x} trackers, the cell measures {m.N_TRACKERS}")
    if twin.p != m.N_CHEB:
        raise BadInput(where, f"twin takes {twin.p} Chebyshev terms, the planner makes {m.N_CHEB}")
    if len(plan.mpc.q_reduced) != twin.r:
        raise BadInput(f"{plan.path}: mpc.q_reduced", f"has {len(plan.mpc.q_reduced)} weights, the twin has {twin.r} PCA modes")
    rho = float(np.max(np.abs(np.linalg.eigvals(twin.A))))
    if rho >= 1.0 and not plan.mpc.allow_unstable_twin:
        raise BadInput(where, f"A has spectral radius {rho:.3f} >= 1: the twin's predictions grow without bound "
                              "(refused unless the plan says [mpc] allow_unstable_twin = true)")


def rls_config(plan: Any) -> RlsConfig:
    """The plan's [adaptation] as the RLS takes it."""
    a = plan.adaptation
    return RlsConfig(
        forgetting=a.forgetting,
        p0=a.p0,
        p_trace_cap=a.max_p_trace,
        error_threshold_mm=a.error_trigger_mm,
        stagnation_threshold_mm=a.stagnation_mm,
        null_directions=(tuple(float(v) for v in chebyshev.start_row(m.N_CHEB)),) if a.exclude_h2 else (),
    )


def plan_reference(plan: Any, twin: Twin, x: np.ndarray, target: np.ndarray, last_rel_error: float | None,
                   z_target: np.ndarray) -> np.ndarray:
    """The lifted reference the MPC plans toward: the target (method "paper") or the safe-side
    share of the way there (method "safe", cellrt/approach.py)."""
    mp = plan.mpc
    if mp.method != "safe":
        return z_target
    rho = approach.uncertainty(last_rel_error, mp.approach_prior, mp.approach_min, mp.approach_max)
    return twin.lift(approach.reference(x, target, rho))


def toolpath_message(u: np.ndarray, job_id: str, cycle: int) -> m.Toolpath:
    """The toolpath of Chebyshev coefficients `u` (mm) on the cell's 20-point grid."""
    z = chebyshev.evaluate(u)
    return m.Toolpath(job_id=job_id, cycle=cycle, y_mm=chebyshev.y_grid(), z_mm=z, coeffs=np.asarray(u, dtype=float))


@dataclass
class Move:
    """The next toolpath and what the twin expects of it."""

    cycle: int  # the cycle this toolpath forms
    coeffs_mm: np.ndarray  # the applied Chebyshev coefficients (the plan's first move)
    toolpath_mm: np.ndarray  # (20,) z on the toolpath grid
    predicted_mm: np.ndarray  # the twin's prediction of the shape after this cycle
    predicted_reduced: np.ndarray  # the same in the twin's reduced (PCA) coordinates
    horizon_mm: list[np.ndarray]  # the decoded predictions after each planned move
    result: MpcResult  # the whole plan
    problem: str = ""  # why this toolpath must not run ('' if it may): never expected, never ignored
    rho: float | None = None  # the safe-side approach's uncertainty the move was planned with


@dataclass
class Update:
    """What one measured cycle did to the twin."""

    cycle: int
    decision: Decision
    updated: bool = False
    delta_b: np.ndarray | None = None
    model_fault: str = ""  # non-empty: the prediction is beyond the plan's limit; B was left alone


@dataclass
class Stop:
    stop: bool
    reason: str  # "tolerance" | "max_cycles" | "overshot" | "no_gain" | ""
    max_error_mm: float


@dataclass
class Restored:
    """What a resumed job knows after its last completed cycle (from cellrt.resume.ResumePoint)."""

    cycle: int
    measured_mm: list[np.ndarray]  # cycles 0..cycle
    last_toolpath_mm: np.ndarray | None
    last_predicted_mm: np.ndarray | None = None  # the twin's prediction of the last measured shape
    b_after: dict[int, np.ndarray] = field(default_factory=dict)  # B after the RLS update of cycle k
    b: np.ndarray | None = None
    p: np.ndarray | None = None
    rls_updates: int = 0
    toolpaths_mm: list[np.ndarray | None] = field(default_factory=list)  # cycles 0..cycle (None: cycle 0)


class FormingController:
    """The state of one forming job's decisions; each method is one decision of the cycle."""

    def __init__(self, plan: Any, twin: Twin, adapt: bool, *, warm_start: bool = False) -> None:
        self.plan = plan
        # The runtime always plans cold; a replay of a log made by a runtime that warm-started
        # from its previous plan needs the same to make the same decisions.
        self.warm_start = warm_start
        self.base_twin = twin
        self.twin = twin
        self.adapt = adapt
        self.mpc = make_mpc(plan, twin)
        self.rls = Rls(B=twin.B, config=rls_config(plan))
        self.target = np.asarray(plan.target.deflection_mm, dtype=float)
        self.z_target = twin.lift(self.target)
        self.cycle = 0
        self.x: np.ndarray | None = None
        self.x0: np.ndarray | None = None  # the initial shape (which way each tracker has to go)
        self.x_prev: np.ndarray | None = None
        self.pred: np.ndarray | None = None
        self.u_applied: np.ndarray | None = None
        self.toolpath_applied: np.ndarray | None = None
        self.last_rel_error: float | None = None  # the twin's last relative prediction error (approach)
        mp = plan.mpc
        # The forming threshold's estimate (cellrt/threshold.py), its prior the plan's or, if the plan
        # names none, the one the twin's inputs were trained beyond; None: the twin's input is the toolpath.
        prior = mp.threshold_mm if mp.threshold_mm is not None else (input_threshold_mm(twin) or None)
        self.threshold = None if prior is None else thr.Threshold(prior, mp.threshold_formed_mm)
        self.u_effective: np.ndarray | None = None  # what the twin was given for the applied move
        # A twin of the local input (cellrt/twin/dead_zone.py): the threshold is the fresh strip's,
        # each point's rises with what that point formed; the toolpaths the part ran set it.
        self.input_model = dead_zone.InputModel.of(twin.header)
        self.local = self.input_model.kind == "local" and self.threshold is not None
        self.toolpaths_run: list[np.ndarray] = []  # (20,) each, cycles 1.. in order
        a = plan.adaptation
        self.gain: gain.GainEstimate | gain.LocalGainEstimate | None = None
        if a.mode == "gain" and self.local:
            self.gain = gain.LocalGainEstimate(twin, self.input_model.hardening, a.gain_min, a.gain_max, prior or 0.0,
                                               gain_sigma=a.gain_sigma, threshold_sigma_mm=a.threshold_sigma_mm,
                                               forgetting=a.gain_forgetting, model_error=a.gain_model_error)
        elif a.mode == "gain":
            self.gain = gain.GainEstimate(twin, a.gain_min, a.gain_max, prior or 0.0,
                                          gain_sigma=a.gain_sigma, threshold_sigma_mm=a.threshold_sigma_mm,
                                          forgetting=a.gain_forgetting, model_error=a.gain_model_error)

    # --- measurements ---------------------------------------------------------------------

    def observe(self, x_mm: np.ndarray) -> None:
        """A measured shape: the current one becomes the previous one."""
        self.x_prev, self.x = self.x, np.asarray(x_mm, dtype=float)
        if self.x0 is None:
            self.x0 = self.x

    def max_error_mm(self) -> float:
        assert self.x is not None, "no measurement yet"
        return float(np.max(np.abs(self.x - self.target)))

    # --- decisions -------------------------------------------------------------------------

    def should_stop(self) -> Stop:
        err = self.max_error_mm()
        if err < self.plan.job.tolerance_mm:
            return Stop(True, "tolerance", err)
        if self.cycle >= self.plan.job.max_cycles:
            return Stop(True, "max_cycles", err)
        scatter = self.plan.job.stop_without_gain_mm
        if scatter is not None and self.cycle > 0:
            why = self.no_gain(scatter)
            if why:
                return Stop(True, why, err)
        return Stop(False, "", err)

    def no_gain(self, scatter_mm: float) -> str:
        """Why no further pass can help ("overshot", "no_gain"), or ''.

        Overshot: every tracker out of tolerance is past its target in the direction it moved from
        the initial shape; passes only bend further. No gain: the next plan's predicted max |x - r|
        is neither within the tolerance nor better than now by at least `scatter_mm` and by the
        twin's last relative prediction error times the pass's predicted change (a predicted gain
        inside what the twin would get wrong is no gain; the plan is made and forgotten: the planner
        is cold, so the pass planned next, if any, is the same)."""
        assert self.x is not None and self.x0 is not None
        tol = self.plan.job.tolerance_mm
        off = np.abs(self.x - self.target) >= tol
        togo = self.target - self.x0
        past = (self.x - self.target) * np.sign(togo) > 0
        if off.any() and np.all(past[off]):
            return "overshot"
        kept = (self.pred, self.u_applied, self.toolpath_applied, self.u_effective)
        try:
            move = self.plan_next()
        finally:
            self.pred, self.u_applied, self.toolpath_applied, self.u_effective = kept
        predicted = float(np.max(np.abs(move.predicted_mm - self.target)))
        # A pass predicted to end within the tolerance is worth running, however small its gain.
        # The gain must also beat the twin's error on this move, as it erred on the last one
        # (relatively, at the tracker it predicted to move most): a gain inside it is not one.
        change = float(np.max(np.abs(move.predicted_mm - self.x)))
        margin = max(scatter_mm, (self.last_rel_error or 0.0) * change)
        if predicted >= tol and self.max_error_mm() - predicted < margin:
            return "no_gain"
        return ""

    def plan_next(self, job_id: str = "") -> Move:
        """Plan from the current measurement; raises MpcError when no plan exists.

        The move is taken as the one to run: its toolpath, coefficients and prediction become the
        applied ones (what the next update compares with).
        """
        assert self.x is not None, "no measurement to plan from"
        z0 = self.twin.lift(self.x)
        prev = self.toolpath_applied if self.plan.mpc.max_change_mm is not None else None
        mp = self.plan.mpc
        rho: float | None = None
        z_ref = plan_reference(self.plan, self.twin, self.x, self.target, self.last_rel_error, self.z_target)
        res = self.solve(z0, z_ref, prev)
        u, u_eff = self.applied_move(res.first_coeffs_mm, prev)
        if mp.method == "safe":
            rho = approach.uncertainty(self.last_rel_error, mp.approach_prior, mp.approach_min, mp.approach_max)
        if rho is not None and mp.overshoot_margin_mm is not None:
            # The safe side at every tracker: grow rho until the pessimistic outcome stays short.
            while rho < mp.approach_max and approach.pessimistic_pass_mm(
                    self.x, self.twin.decode(self.twin.step(z0, u_eff)), self.target, rho,
                    self.plan.job.tolerance_mm) > mp.overshoot_margin_mm:
                rho = min(1.5 * rho + 0.25, mp.approach_max)
                z_ref = self.twin.lift(approach.reference(self.x, self.target, rho))
                res = self.solve(z0, z_ref, prev)
                u, u_eff = self.applied_move(res.first_coeffs_mm, prev)
        if self.local and mp.finish_within_mm is not None and self.x_prev is not None:
            u, u_eff = self.finish(z0, u, u_eff, prev)
        tp = toolpath_message(u, job_id, self.cycle + 1)
        problem = toolpath_problem(tp, self.plan.envelope.z_min_mm, self.plan.envelope.z_max_mm)
        z1 = self.twin.step(z0, u_eff)
        move = Move(
            cycle=self.cycle + 1, coeffs_mm=np.asarray(u, dtype=float), toolpath_mm=np.asarray(tp.z_mm, dtype=float),
            predicted_mm=self.twin.decode(z1), predicted_reduced=self.twin.reduced(z1),
            horizon_mm=[self.twin.decode(z) for z in res.z_pred[1:]], result=res, problem=problem, rho=rho,
        )
        self.pred, self.u_applied, self.toolpath_applied = move.predicted_mm, move.coeffs_mm, move.toolpath_mm
        self.u_effective = u_eff
        return move

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, prev: np.ndarray | None) -> MpcResult:
        """The MPC's plan; with a forming threshold, one whose deepened first move stays inside the limits.

        The planner's moves are effective ones (the part beyond the threshold T); what runs is the
        move deepened by T, scaled up by (D + T) / D for a move of effective depth D. So the plan's
        rows are scaled by D / (D + T): the limits hold for what runs, not only for what was
        planned. D depends on the plan, so the scale is iterated to its fixed point (two or three
        solves: a plan on its depth limit converges to D = 45 - T). Without this, a plan that
        leans on a coefficient's bound is pulled back by the deepening and forms far less than
        planned, cycle after cycle (a stall). The change bound's rows are not cones through 0:
        with one, the deepening's pull-back alone keeps what runs inside."""
        if self.local:
            return self.solve_local(z0, z_ref, prev)
        res = self.mpc.solve(z0, z_ref, z_prev_mm=prev, warm_start=self.warm_start)
        if self.threshold is None or self.threshold.mm <= 0.0 or self.plan.mpc.max_change_mm is not None:
            return res
        scale = 1.0
        for _ in range(SCALE_ITERATIONS):
            d = thr.depth_mm(res.first_coeffs_mm)
            if d <= 0.0:
                return res
            new = d / (d + self.threshold.mm)
            if abs(new - scale) < SCALE_TOLERANCE:
                return res
            scale = new
            res = self.mpc.solve(z0, z_ref, z_prev_mm=prev, warm_start=self.warm_start, bound_scale=scale)
        return res

    def point_thresholds(self) -> np.ndarray:
        """T(y) of the local input model now: the fresh strip's estimate, raised where the part formed."""
        assert self.threshold is not None
        run = np.asarray(self.toolpaths_run, dtype=float).reshape(-1, chebyshev.N_POINTS)
        return dead_zone.thresholds(run, self.threshold.mm, self.input_model.hardening)

    def solve_local(self, z0: np.ndarray, z_ref: np.ndarray, prev: np.ndarray | None) -> MpcResult:
        """The plan whose first move is the toolpath that runs, through the local input map.

        The map from a toolpath to the twin's input is piecewise linear (cellrt/twin/dead_zone.py):
        exact, on the set of points beyond their threshold, as M c + o. So: plan the effective
        moves, deepen the first by the threshold at its deepest point as the first guess, then plan
        again with the first move's input linearised at the guess, and again at that plan's first
        move, until the set of points beyond their threshold stays the same (then the plan is
        exact for the map), or `LOCAL_ITERATIONS` solves. The first move's limits are those of the
        toolpath that runs; the later moves are the model's inputs (they never run as planned)."""
        t = self.point_thresholds()
        res = self.mpc.solve(z0, z_ref, z_prev_mm=prev, warm_start=self.warm_start)
        v = res.first_coeffs_mm
        z = chebyshev.evaluate(v)
        i = int(np.argmax(np.abs(z)))
        if abs(z[i]) <= 1e-9:
            return res  # no pass planned
        guess = v * (abs(z[i]) + t[i]) / abs(z[i])
        for _ in range(LOCAL_ITERATIONS):
            key = _piece(guess, t)
            res = self.mpc.solve(z0, z_ref, z_prev_mm=prev, warm_start=self.warm_start,
                                 first_input=dead_zone.linearize(guess, t))
            guess = res.first_coeffs_mm
            if np.array_equal(_piece(guess, t), key):
                break
        return res

    def finish(self, z0: np.ndarray, u: np.ndarray, u_eff: np.ndarray,
               prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The MPC's first move, or the finishing move (cellrt/finish.py) where that one predicts
        every tracker within `finish_within_mm` of its target and a smaller largest error."""
        t = self.point_thresholds()
        lo, hi = self.mpc.bounds(self.mpc._z_prev(prev))
        m = self.mpc.m_move
        cand = finish.finishing_move(self.twin, z0, self.target, t, u, self.mpc.e, self.mpc.row_g, lo[:m], hi[:m])
        if cand is None:
            return u, u_eff
        mpc_err = float(np.max(np.abs(self.twin.decode(self.twin.step(z0, u_eff)) - self.target)))
        if cand[2] < self.plan.mpc.finish_within_mm and cand[2] < mpc_err:
            return cand[0], dead_zone.effective(cand[0], t)
        return u, u_eff

    def applied_move(self, planned: np.ndarray, z_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The move to run and the twin's input for it: the plan's first move itself, or (with a
        forming threshold) its dead-zone inverse kept inside the first move's limits; with the local
        input, the plan's first move is what runs, and its input is the map's (exact)."""
        planned = np.asarray(planned, dtype=float)
        if self.threshold is None:
            return planned, planned
        if self.local:
            return planned, dead_zone.effective(planned, self.point_thresholds())
        lo, hi = self.mpc.bounds(self.mpc._z_prev(z_prev))
        m = self.mpc.m_move
        u = thr.deepen(planned, self.threshold.mm, self.mpc.row_g, lo[:m], hi[:m])
        return u, thr.effective(u, self.threshold.mm)

    def begin_cycle(self) -> int:
        """The planned move is about to run: from here on everything belongs to the next cycle."""
        self.cycle += 1
        if self.toolpath_applied is not None:
            self.toolpaths_run.append(np.asarray(self.toolpath_applied, dtype=float))
        return self.cycle

    def update(self) -> Update:
        """Compare the measurement with the prediction, and adapt B if a trigger fires."""
        assert self.x is not None and self.x_prev is not None and self.pred is not None and self.u_applied is not None
        a = self.plan.adaptation
        d = decide(self.x, self.pred, self.x_prev, a.error_trigger_mm, a.stagnation_mm)
        self.last_rel_error = approach.relative_error(self.x_prev, self.pred, self.x, self.plan.job.tolerance_mm)
        out = Update(self.cycle, d)
        limit = self.plan.motion.max_model_error_mm
        if limit is not None and d.max_error_mm > limit:
            out.model_fault = (f"the twin's prediction is {d.max_error_mm:.2f} mm off the measurement "
                               f"(limit {limit} mm): the model no longer describes the strip")
            return out
        if self.gain is not None:
            # The gain and the threshold from the job's measured cycles (cellrt/gain.py), on the
            # plan's triggers as RLS, so that the update is logged with the trigger that fired.
            added = (self.adapt and d.update
                     and (self.gain.add(self.x_prev, self.toolpaths_run, self.x)
                          if isinstance(self.gain, gain.LocalGainEstimate)
                          else self.gain.add(self.x_prev, self.u_applied, self.x)))
            if added:
                b = self.gain.gain * self.base_twin.B
                out.delta_b = b - self.twin.B
                self.rls.B = b
                self.set_b(b)
                if self.threshold is not None:
                    self.threshold.mm = self.gain.threshold_mm
                out.updated = True
            return out
        u_model = self.u_applied
        if self.threshold is not None:
            assert self.u_effective is not None
            # What the twin was told the move does beyond the threshold; a move that formed nothing
            # says only that the threshold is deeper (no information on the gain).
            u_model = self.u_effective
            learned = (self.adapt and not self.local and self.threshold.formed_mm is not None
                       and self.threshold.learn(self.u_applied, self.x_prev, self.pred, self.x))
            if learned or not u_model.any():
                return out
        if self.adapt and d.update:
            out.delta_b = self.rls.update_from_measurement(self.twin, self.x_prev, u_model, self.x)
            self.set_b(self.rls.B)
            out.updated = True
        return out

    def set_b(self, b: np.ndarray) -> None:
        """B changed (an RLS update, or a resumed job's B from its log): the twin and the MPC follow."""
        self.twin = self.base_twin.with_B(b)
        self.mpc.set_b(b)

    def expect(self, cycle: int, predicted_mm: np.ndarray, coeffs_mm: np.ndarray, toolpath_mm: np.ndarray) -> None:
        """A move that ran without this controller planning it (a resumed job's interrupted toolpath)."""
        self.cycle = cycle
        self.pred = np.asarray(predicted_mm, dtype=float)
        self.u_applied = np.asarray(coeffs_mm, dtype=float)
        self.toolpath_applied = np.asarray(toolpath_mm, dtype=float)
        if self.threshold is not None:  # the input it was, before its own hardening
            self.u_effective = (dead_zone.effective(self.u_applied, self.point_thresholds()) if self.local
                                else thr.effective(self.u_applied, self.threshold.mm))
        self.toolpaths_run.append(self.toolpath_applied)

    def restore(self, r: Restored) -> None:
        """The state after a log's last completed cycle, with the planner's history replayed.

        The same B updates and solves in the same order: a solver keeps state between solves
        (OSQP's step size among it), so this is what makes the next plan the one the job would have
        made.
        """
        for b in r.b_after.values():
            if b.shape != self.base_twin.B.shape:
                raise ValueError(f"B in the log is {b.shape}, the twin's is {self.base_twin.B.shape}")
        self.cycle = r.cycle
        self.toolpaths_run = [np.asarray(tp, dtype=float) for tp in r.toolpaths_mm[1:r.cycle + 1] if tp is not None]
        self.x = np.asarray(r.measured_mm[-1], dtype=float)
        self.x0 = np.asarray(r.measured_mm[0], dtype=float)
        self.x_prev = np.asarray(r.measured_mm[-2], dtype=float) if len(r.measured_mm) > 1 else None
        if r.last_toolpath_mm is not None:
            self.toolpath_applied = np.asarray(r.last_toolpath_mm, dtype=float)
        if self.x_prev is not None and r.last_predicted_mm is not None:
            self.last_rel_error = approach.relative_error(self.x_prev, r.last_predicted_mm, self.x,
                                                          self.plan.job.tolerance_mm)
        for j, x in enumerate(r.measured_mm[:-1]):
            if j in r.b_after:
                self.set_b(r.b_after[j])
            self.mpc.solve(self.twin.lift(np.asarray(x)), self.z_target, warm_start=False)
        if r.cycle in r.b_after:
            self.set_b(r.b_after[r.cycle])
        if self.gain is not None and self.adapt:
            # The gain and the threshold are fitted to every updated cycle: the same cycles again.
            for k in sorted(r.b_after):
                tp = r.toolpaths_mm[k] if 0 < k < len(r.toolpaths_mm) else None
                if tp is not None and isinstance(self.gain, gain.LocalGainEstimate):
                    self.gain.add(r.measured_mm[k - 1], self.toolpaths_run[:k], r.measured_mm[k])
                elif tp is not None:
                    self.gain.add(r.measured_mm[k - 1], chebyshev.fit(np.asarray(tp, dtype=float)), r.measured_mm[k])
            if self.threshold is not None:
                self.threshold.mm = self.gain.threshold_mm
        if r.b is not None:
            self.rls.B = r.b.copy()
            if r.p is not None:
                self.rls.P = r.p.copy()
            self.rls.updates = r.rls_updates


def _piece(coeffs_mm: np.ndarray, thresholds_mm: np.ndarray) -> np.ndarray:
    """Which piece of the local input map a toolpath is on: per point, -1 / 0 / +1 (beyond its
    threshold downward, inside the dead zone, beyond it upward)."""
    z = chebyshev.evaluate(np.asarray(coeffs_mm, dtype=float))
    return np.sign(z) * (np.abs(z) > thresholds_mm)
