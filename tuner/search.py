"""The search: a global phase with Optuna (CMA-ES on the feasibility-penalised objective,
constrained TPE, or random), then a local phase with the exact CasADi gradients (SLSQP in log
gains, under the same constraints). Candidates are evaluated in batches on both cores.

Determinism: the same spec and seed give the same result whenever the simulation budget, not
the wall-clock budget, ends the search.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import optuna
from optuna.distributions import BaseDistribution, FloatDistribution
from scipy.optimize import minimize

from models.certificate import q_minors
from tuner.executor import GRADIENT_COST
from tuner.gains import DEFAULT_GAINS
from tuner.jobspec import Bound, JobSpec
from tuner.objective import INFEASIBLE, Evaluation, Objective, aggregate
from tuner.rollout import DEFAULT_SUBSTEPS, model_key, prefetch_models

log = logging.getLogger(__name__)
optuna.logging.set_verbosity(optuna.logging.WARNING)

ProgressFn = Callable[..., None]
StopFn = Callable[[], bool]


RACE_RUNS = 4  # CMA-ES runs raced in the global phase
RACE_MIN_GENERATIONS = 15  # a run needs at least this many generations to be worth racing
RACE_CUTS = (0.3, 0.6)  # fractions of the global phase at which the worse half of the runs stops
INIT_SAMPLES = 128  # Sobol points that choose the race's starts (at most 4 % of the budget)
START_SEPARATION = 0.5  # least distance of two starts in the unit box
POLISH = 2  # basins (best points of the race's best runs) polished by the local phase
FINE_PICK = 6  # finalists compared at FINE_FACTOR x the substeps (at most 2 % of the budget)
FINE_FACTOR = 4
FINE_SPREAD = 0.1  # finalists within this fraction of the best objective
GAP_SLACK_DEG = 3e-3  # [deg] added to a measured substep gap of the largest angle (`Search._substep_gap`):
# the quantiser moves it by up to ~3e-3 deg at random (`tuner.converge.MAX_DEG_TOLERANCE`)
CONVERGED_PICK = 6  # finalists simulated at converged substeps for the final pick (at most 5 % of the budget)
CONVERGED_COST = 31  # simulations a converged run costs at most (2 to 32 substeps: 1 + 2 + 4 + 8 + 16)
GAP_POINTS = 3  # points the gap is measured at (at most; within 5 % of the budget, `_converged_count`)
GAP_AT = 0.6  # fraction of the global phase (simulations or wall time) at which the gap is measured


@dataclass
class _Run:
    """One CMA-ES run of the race: its optimiser, index and best penalised value so far."""

    es: Any
    index: int
    best: float = math.inf
    best_eval: Evaluation | None = None


class BudgetExhausted(Exception):
    """Internal: the local phase ran out of budget."""


class Stopped(Exception):
    """The caller asked the search to stop (cancel, drain)."""


@dataclass
class SearchResult:
    best: Evaluation
    history: list[tuple[int, float]]  # (simulations so far, best feasible objective so far)
    importances: dict[str, float]
    stats: dict[str, Any] = field(default_factory=dict)
    # The best's metrics per scenario at FINE_FACTOR x the substeps, when the fine pick ran them.
    fine_metrics: list[dict[str, Any]] | None = None


@dataclass
class Space:
    """Search space: the searched gains with their bounds, plus fixed values."""

    bounds: dict[str, Bound]
    fixed: dict[str, float]

    def distributions(self) -> dict[str, BaseDistribution]:
        return {
            n: FloatDistribution(b.low / 10 if b.allow_zero else b.low, b.high, log=b.log) for n, b in self.bounds.items()
        }

    def decode(self, params: Mapping[str, float]) -> dict[str, float]:
        out = dict(self.fixed)
        for n, b in self.bounds.items():
            v = float(params[n])
            out[n] = 0.0 if b.allow_zero and v < b.low else min(max(v, b.low), b.high)
        return out

    def encode(self, gains: Mapping[str, float]) -> dict[str, float] | None:
        """Optuna params of a gain set, or None when it lies outside the space."""
        out = {}
        for n, b in self.bounds.items():
            v = float(gains.get(n, 0.0))
            if v == 0.0 and b.allow_zero:
                v = b.low / math.sqrt(10)
            if not (b.low / 10 if b.allow_zero else b.low) <= v <= b.high:
                return None
            out[n] = v
        return out


def converged_cost(metrics: list[dict[str, Any]]) -> int:
    """Simulations that runs at converged substeps cost (`tuner.converge`: each doubled from
    `DEFAULT_SUBSTEPS` to its `substeps`, a run at n substeps costing n / `DEFAULT_SUBSTEPS`)."""
    return sum(2 * int(m.get("substeps", DEFAULT_SUBSTEPS)) // DEFAULT_SUBSTEPS - 1 for m in metrics)


def _sampler(spec: JobSpec) -> optuna.samplers.BaseSampler:
    seed = spec.seed
    kind = spec.strategy.global_
    if kind == "tpe":
        # constrained TPE: each trial carries `set_constraint("violation", v)` (<= 0 feasible)
        return optuna.samplers.TPESampler(
            seed=seed, n_startup_trials=min(40, max(10, spec.budget.max_simulations // 50)), multivariate=True,
        )
    # "random", and "cmaes", which runs in `Search._cma` (the cmaes package) and only adds its
    # finished trials to the study: the study's own sampler then never samples.
    return optuna.samplers.RandomSampler(seed=seed)


class Search:
    def __init__(
        self,
        spec: JobSpec,
        objective: Objective,
        *,
        storage: str | None = None,
        study_name: str | None = None,
        progress: ProgressFn | None = None,
        should_stop: StopFn | None = None,
    ) -> None:
        self.spec = spec
        self.obj = objective
        self.space = Space(spec.search_bounds(), dict(spec.fixed))
        self.storage = storage
        self.study_name = study_name or f"{spec.name}-{spec.seed}"
        self.progress = progress or (lambda *a, **k: None)
        self.should_stop = should_stop or (lambda: False)
        self.best: Evaluation | None = None
        self.history: list[tuple[int, float]] = []
        self.phase = "global"
        self.basins: list[Evaluation] = []
        self.top: list[Evaluation] = []  # the best distinct feasible candidates seen  # best point of each global run, best run first
        self.race: dict[str, Any] = {}
        self.fine_pick: dict[str, Any] = {}
        self.fine_metrics: list[dict[str, Any]] | None = None  # of `fine_best`, set by `_fine_pick`
        self.fine_best: Evaluation | None = None
        self.substep_gap: dict[str, Any] = {}
        self._gap_measured = False
        self.finalists: list[Evaluation] = []  # the local phase's results (`_polish`)
        self.converged_pick: dict[str, Any] = {}
        # Points `_substep_gap` simulated at converged substeps that met every constraint there,
        # with their converged objective: the final pick's fallback (`_converged_pick`).
        self.verified: list[tuple[Evaluation, float]] = []

    # -- bookkeeping -------------------------------------------------------------------------
    def _better(self, e: Evaluation) -> bool:
        if self.best is None:
            return True
        if e.feasible != self.best.feasible:
            return e.feasible
        return e.penalised < self.best.penalised

    def _consider(self, evals: list[Evaluation]) -> None:
        for e in evals:
            if self._better(e):
                self.best = e
            better = len(self.top) < FINE_PICK or e.penalised < self.top[-1].penalised
            if e.feasible and better and all(t.gains != e.gains for t in self.top):
                self.top = sorted([*self.top, e], key=lambda t: t.penalised)[:FINE_PICK]
        if self.best is not None and self.best.feasible:
            val = float(self.best.objective)  # type: ignore[arg-type]
            if not self.history or val < self.history[-1][1]:
                self.history.append((self.obj.simulations, val))
        self._report()

    def _report(self) -> None:
        best = self.best.objective if self.best is not None and self.best.feasible else None
        self.progress(self.obj.simulations, best, phase=self.phase, rejected=self.obj.rejected)
        if self.should_stop():
            raise Stopped()

    def _out_of_budget(self, fraction: float) -> bool:
        b = self.spec.budget
        return self.obj.simulations >= b.max_simulations * fraction or self.obj.elapsed_s >= b.max_wall_s * fraction

    # -- phases ------------------------------------------------------------------------------
    def run(self) -> SearchResult:
        local_frac = self.spec.strategy.local_fraction if self.spec.strategy.local != "none" else 0.0
        local = local_frac > 0 and self._local_reachable(local_frac)
        if self.spec.strategy.local == "slsqp":  # the fine pick's models compile while the global phase runs
            base = self.spec.substeps or DEFAULT_SUBSTEPS
            prefetch_models(model_key(sc, self.obj.controller, FINE_FACTOR * base) for sc in self.obj.scenarios)
        if local:  # compile the gradient code while the global phase runs
            for prep in self.obj.preps:
                prep.model.prefetch_derivatives()
        self._open_record()
        try:
            study = self._global(1.0 - local_frac)
            if local and not self._out_of_budget(1.0):
                self._polish()
            elif self.spec.strategy.local == "slsqp" and not self._out_of_budget(1.0):
                self._final_picks_only()
            self._converged_pick()
        finally:  # also when stopped (cancel, drain): the checkpoint lets a retry continue
            self._mirror([], [], final=True)
        assert self.best is not None
        fine = self.fine_metrics if self.fine_metrics is not None and self.fine_best is self.best else None
        return SearchResult(self.best, self.history, _importances(study), self._stats(study), fine)

    def _stats(self, study: optuna.Study) -> dict[str, Any]:
        return {
            "simulations": self.obj.simulations,
            "rollouts": self.obj.rollouts,
            "gradient_evaluations": self.obj.gradients,
            "rejected_by_certificate": self.obj.rejected,
            "trials": len(study.trials),
            "wall_s": round(self.obj.elapsed_s, 3),
            "race": self.race,
            "fine_pick": self.fine_pick,
            "substep_gap": self.substep_gap,
            "converged_pick": self.converged_pick,
        }

    def _warm_starts(self) -> list[dict[str, float]]:
        return [dict(DEFAULT_GAINS[self.obj.controller])] + [dict(w) for w in self.spec.warm_start]

    def _global(self, fraction: float) -> optuna.Study:
        """The sampler works on an in-memory study (every candidate, for the sampler and the
        importances); the study of record in `storage` (if any) gets the improvements and a
        checkpoint of the simulation count, so a restarted job continues where it stopped.
        (Optuna's RDB storage costs ~25 ms per trial: recording every candidate there would
        make the queue several times slower than the search itself.)"""
        dists = self.space.distributions()
        warm = [p for p in (self.space.encode(w) for w in self._warm_starts()) if p is not None]
        study = optuna.create_study(direction="minimize", sampler=_sampler(self.spec))
        resumed = None
        if self.record is not None:
            done = [t for t in self.record.trials if t.state == optuna.trial.TrialState.COMPLETE]
            if done:  # a resumed job: account for the work already done, restart from its best
                self.obj.simulations += int(self.record.user_attrs.get("simulations", 0))
                study.add_trials(done)
                best_t = min(done, key=lambda t: t.value if t.value is not None else math.inf)
                self._recorded_best = best_t.value if best_t.value is not None else math.inf
                resumed = best_t.params
                self._consider(self.obj.evaluate([self.space.decode(resumed)]))
        if self.spec.strategy.global_ == "cmaes":
            self._cma(study, fraction, warm if resumed is None else [], resumed)
            return study
        if resumed is None:
            for p in warm:
                study.enqueue_trial(p, skip_if_exists=True)
        tpe = self.spec.strategy.global_ == "tpe"
        n_sc = len(self.obj.scenarios)
        while not self._out_of_budget(fraction):
            left = int(self.spec.budget.max_simulations * fraction) - self.obj.simulations
            size = max(1, min(self.spec.strategy.batch_size, math.ceil(left / n_sc)))
            trials = [study.ask(dists) for _ in range(size)]
            evals = self.obj.evaluate([self.space.decode(t.params) for t in trials])
            for t, e in zip(trials, evals, strict=True):
                t.set_user_attr("feasible", e.feasible)
                t.set_constraint("violation", 0.0 if e.feasible else max(e.violation, 1e-9))
                value = (e.objective if e.objective is not None else INFEASIBLE) if tpe and e.admissible else e.penalised
                study.tell(t, value)
            self._mirror([t.params for t in trials], evals)
            self._consider(evals)
        return study

    def _open_record(self) -> None:
        self.record: optuna.Study | None = None
        self._recorded_best = math.inf
        self._checkpoint_at = 0.0
        if self.storage is not None:
            self.record = optuna.create_study(
                study_name=self.study_name, storage=self.storage, direction="minimize", load_if_exists=True
            )

    def _mirror(self, params: list[dict[str, float]], evals: list[Evaluation], final: bool = False) -> None:
        """Write a batch's best candidate to the study of record if it improves on what is
        recorded, and checkpoint the simulation count (at most every 2 s, and at the end)."""
        if self.record is None:
            return
        if evals:
            i = int(np.argmin([e.penalised for e in evals]))
            if evals[i].penalised < self._recorded_best:
                self._recorded_best = evals[i].penalised
                self.record.add_trial(optuna.trial.create_trial(
                    params=params[i], distributions=self.space.distributions(), value=evals[i].penalised,
                    user_attrs={"feasible": evals[i].feasible, "simulations": self.obj.simulations},
                ))
        now = self.obj.elapsed_s
        if final or now - self._checkpoint_at >= 2.0:
            self._checkpoint_at = now
            self.record.set_user_attr("simulations", self.obj.simulations)

    def _record(self, study: optuna.Study, params: list[dict[str, float]], evals: list[Evaluation]) -> None:
        """Keep every evaluated candidate in the in-memory study; mirror the best."""
        dists = self.space.distributions()
        study.add_trials([
            optuna.trial.create_trial(params=p, distributions=dists, value=e.penalised, user_attrs={"feasible": e.feasible})
            for p, e in zip(params, evals, strict=True)
        ])
        self._mirror(params, evals)

    def _cma(
        self, study: optuna.Study, fraction: float, warm: list[dict[str, float]], resumed: dict[str, float] | None
    ) -> None:
        """CMA-ES (the `cmaes` package, ask/tell in process) in log-gain coordinates on the
        feasibility-penalised objective: a race of several runs from different starts, the
        worse half dropped at fixed points of the budget, IPOP restarts (population doubled from
        a random start) when a run converges. Every candidate is recorded in the Optuna study."""
        import cmaes

        dists = self.space.distributions()
        names = list(dists)
        fdists = [d for d in dists.values() if isinstance(d, FloatDistribution)]
        logs = [d.log for d in fdists]
        to_z = lambda p: np.array([math.log(p[n]) if lg else p[n] for n, lg in zip(names, logs, strict=True)])  # noqa: E731
        lo = np.array([math.log(d.low) if d.log else d.low for d in fdists])
        hi = np.array([math.log(d.high) if d.log else d.high for d in fdists])
        rng = np.random.default_rng(self.spec.seed)

        def params_of(z: np.ndarray) -> dict[str, float]:
            zc = np.clip(z, lo, hi)
            out = {}
            for n, lg, v, d in zip(names, logs, zc, fdists, strict=True):
                out[n] = float(min(max(math.exp(v) if lg else v, d.low), d.high))
            return out

        def run_batch(params: list[dict[str, float]]) -> list[Evaluation]:
            evals = self.obj.evaluate([self.space.decode(p) for p in params])
            self._record(study, params, evals)
            self._consider(evals)
            return evals

        # CMA works on the unit box u = (z - lo) / (hi - lo): every gain gets a step in proportion
        # to its (log) range.
        width = hi - lo
        unit = lambda z: (z - lo) / width  # noqa: E731
        if warm:
            run_batch(warm)  # the paper's gains and the user's starts: evaluated, not followed
        dim = len(names)
        popsize = max(self.spec.strategy.batch_size, 8)
        box = np.c_[np.zeros(dim), np.ones(dim)]
        b = self.spec.budget
        start_sims = self.obj.simulations
        end_sims = b.max_simulations * fraction
        # A race of RACE_RUNS CMA-ES runs from different starts, one generation of each per
        # batch; at each of RACE_CUTS (fractions of the global phase's simulations) the worse half
        # of the runs (by the best value each has found) stops: the budget goes to the best
        # basins. A run that converges restarts with a doubled population (IPOP) from a random
        # start. A resumed job continues one run from its recorded best.
        # as many runs as the budget affords RACE_MIN_GENERATIONS generations each (at most
        # RACE_RUNS); one run (a job with many scenarios and few candidates) starts at the centre
        affordable = (end_sims - start_sims) / (len(self.obj.scenarios) * popsize * RACE_MIN_GENERATIONS)
        n_runs = 1 if resumed is not None else int(min(RACE_RUNS, max(1, affordable)))
        if resumed is not None:
            means, sigma = [unit(to_z(resumed))], 0.1
        elif n_runs == 1:
            means, sigma = [np.full(dim, 0.5)], 0.2
        else:
            means, sigma = self._race_starts(run_batch, params_of, lo, width, dim, n_runs), 0.2
        runs: list[_Run] = []
        for k, mean in enumerate(means):
            runs.append(_Run(cmaes.CMA(mean=np.clip(mean, 0, 1), sigma=sigma, bounds=box,
                                       seed=self.spec.seed * 1000 + k, population_size=popsize), k))
        cuts = [start_sims + c * (end_sims - start_sims) for c in RACE_CUTS]
        dropped: list[_Run] = []
        restarts = 0
        while not self._out_of_budget(fraction):
            runs.sort(key=lambda r: (r.best, r.index))  # the best runs first (budget order)
            for r in runs:
                if r.es.should_stop():  # IPOP restart of this run
                    restarts += 1
                    r.es = cmaes.CMA(mean=rng.uniform(0.2, 0.8, dim), sigma=0.2, bounds=box,
                                     seed=self.spec.seed * 1000 + 100 * restarts + r.index,
                                     population_size=2 * r.es.population_size)
            # the runs whose generations fit in the global phase's budget (the first: in the
            # whole budget, so the global phase may run one generation into the local phase's
            # share, as a single run would, but never past `max_simulations`)
            n_sc, left = len(self.obj.scenarios), end_sims - self.obj.simulations
            going: list[_Run] = []
            for r in runs:
                room = left if going else b.max_simulations - self.obj.simulations
                if sum(x.es.population_size for x in going + [r]) * n_sc > room:
                    break
                going.append(r)
            if not going:
                break
            asks = [[r.es.ask() for _ in range(r.es.population_size)] for r in going]
            flat = [u for us in asks for u in us]
            evals = run_batch([params_of(lo + u * width) for u in flat])
            i = 0
            for r, us in zip(going, asks, strict=True):
                part = evals[i : i + len(us)]
                i += len(us)
                r.es.tell([(u, e.penalised) for u, e in zip(us, part, strict=True)])
                top = min(part, key=lambda e: e.penalised)
                if top.penalised < r.best:
                    r.best, r.best_eval = top.penalised, top
            if not self._gap_measured and self._phase_done(fraction) >= GAP_AT:
                self._substep_gap([self.best, *(r.best_eval for r in runs if r.best_eval is not None)])
                for r in runs:
                    if r.best_eval is not None:
                        r.best_eval = self.obj.rescore(r.best_eval)
                        r.best = r.best_eval.penalised
            while cuts and self.obj.simulations >= cuts[0] and len(runs) > 1:
                cuts.pop(0)
                ranked = sorted(runs, key=lambda r: (r.best, r.index))
                runs, out = ranked[: max(1, len(runs) // 2)], ranked[max(1, len(runs) // 2) :]
                dropped += out
        self.race = {"runs": n_runs, "restarts": restarts, "survivors": [r.index for r in runs]}
        ranked = sorted(runs, key=lambda r: (r.best, r.index)) + sorted(dropped, key=lambda r: (r.best, r.index))
        self.basins = [r.best_eval for r in ranked if r.best_eval is not None]

    def _race_starts(
        self, run_batch: Callable[[list[dict[str, float]]], list[Evaluation]],
        params_of: Callable[[np.ndarray], dict[str, float]], lo: np.ndarray, width: np.ndarray, dim: int,
        n_runs: int,
    ) -> list[np.ndarray]:
        """The race's start points: the best `RACE_RUNS` mutually distant points (in the unit
        box) of a scrambled Sobol sample of `INIT_SAMPLES` points (so a basin at the edge of a
        range, e.g. a large adaptation gain, is seen before any run commits)."""
        from scipy.stats import qmc

        n0 = min(INIT_SAMPLES, max(16, int(self.spec.budget.max_simulations * 0.04 / len(self.obj.scenarios))))
        n0 = 2 ** int(math.log2(n0))  # Sobol's balance needs a power of 2
        pts = qmc.Sobol(dim, scramble=True, seed=self.spec.seed).random(n0)
        evals = run_batch([params_of(lo + u * width) for u in pts])
        chosen: list[int] = []
        for i in np.argsort([e.penalised for e in evals], kind="stable"):
            if all(np.linalg.norm(pts[i] - pts[j]) > START_SEPARATION for j in chosen):
                chosen.append(int(i))
            if len(chosen) == n_runs:
                break
        means = [np.clip(pts[i], 0.1, 0.9) for i in chosen]
        return means + [np.full(dim, 0.5)] * (n_runs - len(means))

    def _final_reserve(self) -> int:
        """Simulations kept for the final picks (`_fine_pick`, and `_converged_pick` when the job
        leaves the substeps to convergence), out of the local phase's share."""
        n_sc = len(self.obj.scenarios)
        reserve = self._fine_count() * n_sc * FINE_FACTOR
        if self.spec.substeps is None:
            reserve += self._converged_count() * n_sc * CONVERGED_COST
        return reserve

    def _local_reachable(self, local_frac: float) -> bool:
        """Whether the local phase's share of the simulations leaves, after the final picks'
        reserve, room for one gradient step (and its re-check) on every scenario. When it does
        not (a campaign round's job: 5 % local, the reserve 6.7 %), no gradient step could run:
        its code is neither compiled nor waited for (on spool55-latency-sag-drift, three 3.4 MB
        gradient libraries compiled beside the search, 14 s each on the two cores it used)."""
        left = local_frac * self.spec.budget.max_simulations - self._final_reserve()
        return left >= (GRADIENT_COST + 2) * len(self.obj.scenarios)

    def _final_picks_only(self) -> None:
        """The end of a search whose local phase has no room (`_local_reachable`): the substep
        gap if not measured yet, then the fine pick among the best seen."""
        self._gap_before_the_end()
        assert self.best is not None
        self._fine_pick([self.best, *self.top])

    def _gap_before_the_end(self) -> None:
        """The substep gap (`_substep_gap`) at the best and the best basins, if the global phase did
        not measure it (a phase other than CMA-ES, or one too short to reach `GAP_AT`)."""
        assert self.best is not None
        if not self._gap_measured:
            self._substep_gap([self.best, *[e for e in self.basins if e.feasible][:POLISH]])

    def _polish(self) -> None:
        """The local phase: SLSQP from the best point of each of the best `POLISH` basins (the
        race's runs, best first), the local budget shared out; then the final pick among the
        polished points and the global best (`_fine_pick`)."""
        self._gap_before_the_end()
        assert self.best is not None
        starts = [e for e in self.basins if e.feasible][:POLISH] or [self.best]
        reserve = self._final_reserve()
        finalists = [self.best]
        for k, start in enumerate(starts):
            left = self.spec.budget.max_simulations - reserve - self.obj.simulations
            limit = self.obj.simulations + left / (len(starts) - k)
            self.best_local: Evaluation | None = None
            with contextlib.suppress(BudgetExhausted):
                self._local(start, limit)
            if self.best_local is not None:
                finalists.append(self.best_local)
            if self._out_of_budget(1.0):
                break
        self.finalists = finalists
        self._fine_pick(finalists + self.top)

    def _phase_done(self, fraction: float) -> float:
        """How much of a phase ending at `fraction` of the budget is done (simulations or wall time)."""
        b = self.spec.budget
        return max(self.obj.simulations / (b.max_simulations * fraction), self.obj.elapsed_s / (b.max_wall_s * fraction))

    def _substep_gap(self, points: list[Evaluation | None]) -> None:
        """At `GAP_AT` of CMA-ES's global phase (else before the local phase): per scenario, how
        far the largest angle of `points` (the best so far and the runs' or the polish's starts,
        at most `GAP_POINTS`) at converged substeps (`tuner.simulate.simulate_many`) exceeds the
        search's own; where it does, that gap plus `GAP_SLACK_DEG` is added to the
        margin the rest of the search keeps (`Objective.angle_offsets_deg`) and every kept
        evaluation is judged again. A gain set reports its metrics at converged substeps (and a
        campaign judges them), while the search runs coarser: on stiff models (a 55 Hz spool
        with encoder latency, a supply that sags with a lag) the optimum the search put at its
        margin sat 0.01-0.015 deg past it converged. Only when the job leaves the substeps to
        convergence (`substeps` unset); the runs count in the budget at their substeps' cost."""
        self._gap_measured = True
        if self.spec.substeps is not None:
            return
        pts: list[Evaluation] = []
        for e in points:
            if e is not None and e.feasible and e.metrics and all(p.gains != e.gains for p in pts):
                pts.append(e)
        pts = pts[: min(GAP_POINTS, self._converged_count())]
        if not pts:
            return
        gaps: list[float] = []
        per = self._at_converged(pts)
        for k, conv in enumerate(per):
            diffs = [float(c["max_deg"]) - float(p.metrics[k]["max_deg"]) for c, p in zip(conv, pts, strict=True)
                     if not c.get("diverged") and c.get("max_deg") is not None and p.metrics[k].get("max_deg") is not None]
            gaps.append(max(diffs, default=0.0))
        zero = [0.0] * len(per)
        for j, e in enumerate(pts):
            judged = self.obj.score(e.gains, [ms[j] for ms in per], zero)
            if judged.feasible and judged.objective is not None:
                self.verified.append((e, float(judged.objective)))
        offsets = [g + GAP_SLACK_DEG if g > 0 else 0.0 for g in gaps]
        self.substep_gap = {"points": len(pts), "gap_deg": [round(g, 6) for g in gaps],
                            "offsets_deg": [round(o, 6) for o in offsets]}
        if not any(offsets):
            return
        self.obj.angle_offsets_deg = offsets
        self.basins = [self.obj.rescore(e) for e in self.basins]
        self.top = sorted((t for t in map(self.obj.rescore, self.top) if t.feasible), key=lambda t: t.penalised)
        assert self.best is not None
        pool = [self.obj.rescore(self.best), *self.top, *self.basins]
        self.best = min(pool, key=lambda e: (not e.feasible, e.penalised))
        self._report()

    def _converged_pick(self) -> None:
        """The final pick at the substeps the gain set reports: of the best `CONVERGED_PICK`
        distinct feasible candidates (the pick so far first, then the local phase's results and
        the best seen, by objective), simulated at converged substeps (`simulate_many`), keep
        the one with the best objective among those that meet every constraint there (the pick
        so far when it does; when none does, it stays). A search at the margin at 2 substeps can
        be past it converged (`_substep_gap` narrows that, this decides it). Only when the job
        leaves the substeps to convergence; counted in the budget at the substeps' cost (reserved
        by the local phase, `_converged_count`)."""
        if self.spec.substeps is not None or self.best is None:
            return
        if not self.best.feasible:
            self._verified_fallback()
            return
        pool: list[Evaluation] = []
        for e in [self.best, *sorted([*self.finalists, *self.top], key=lambda e: e.penalised)]:
            if e.feasible and e.metrics and all(p.gains != e.gains for p in pool):
                pool.append(e)
        n_sc = len(self.obj.scenarios)
        affordable = (self.spec.budget.max_simulations - self.obj.simulations) // (n_sc * CONVERGED_COST)
        pool = pool[: min(self._converged_count(), affordable)]
        if not pool:
            return
        per = self._at_converged(pool)
        zero = [0.0] * len(per)  # converged: judged as reported
        judged = [self.obj.score(e.gains, [ms[j] for ms in per], zero) for j, e in enumerate(pool)]
        ok = [j for j, c in enumerate(judged) if c.feasible]
        self.converged_pick = {"candidates": len(pool), "feasible": [c.feasible for c in judged],
                               "objective": [c.objective for c in judged], "kept": None}
        if not ok:
            self._verified_fallback()
            return
        pick = 0 if 0 in ok else min(ok, key=lambda j: judged[j].penalised)
        self.converged_pick["kept"] = pick
        self._settle(pool[pick])
        self._report()

    def _verified_fallback(self) -> None:
        """When no final candidate meets every constraint at converged substeps: the best point
        `_substep_gap` found to meet them there (its converged objective; judged again at the
        search's substeps and margins, which it must still meet), if any. On spool55-latency-sag-drift
        (2026-12-25, evening) the gap measurement saw 8e-5 deg at the points it measured while the
        gains the search picked reached 95.50 deg converged on a corner: the gap is not uniform
        over the gains, and without this the search returns gains it cannot call safe even when
        it has simulated some that hold."""
        ok = [(f, obj) for e, obj in self.verified if (f := self.obj.rescore(e)).feasible]
        self.converged_pick["verified_fallback"] = None
        if not ok:
            return
        e, obj = min(ok, key=lambda eo: eo[1])
        self.converged_pick["verified_fallback"] = {"candidates": len(self.verified), "objective": obj}
        self._settle(e)
        self._report()

    def _settle(self, e: Evaluation) -> None:
        """A final pick (`_fine_pick`, `_converged_pick`) makes `e` the result; the history ends
        at its objective (a pick can keep a candidate that was not the best at the search's
        substeps: the history then rises at its last entry)."""
        self.best = e
        if e.feasible and self.history and self.history[-1][1] != float(e.objective):  # type: ignore[arg-type]
            self.history.append((self.obj.simulations, float(e.objective)))  # type: ignore[arg-type]

    def _at_converged(self, evals: list[Evaluation]) -> list[list[dict[str, Any]]]:
        """The metrics of `evals`' gains at converged substeps, [scenario][candidate]
        (`tuner.simulate.simulate_many`), counted in the budget (`converged_cost`)."""
        from tuner.simulate import simulate_many

        per = [simulate_many(sc, [e.gains for e in evals], self.obj.controller) for sc in self.obj.scenarios]
        self.obj.simulations += sum(converged_cost(ms) for ms in per)
        return per

    def _converged_count(self) -> int:
        """Finalists the converged pick compares: `CONVERGED_PICK`, at most 5 % of the budget."""
        per = len(self.obj.scenarios) * CONVERGED_COST
        return min(CONVERGED_PICK, int(0.05 * self.spec.budget.max_simulations / per))

    def _fine_count(self) -> int:
        """Finalists the fine pick compares: `FINE_PICK`, at most 2 % of the budget."""
        per = len(self.obj.scenarios) * FINE_FACTOR
        return min(FINE_PICK, int(0.02 * self.spec.budget.max_simulations / per))

    def _fine_pick(self, finalists: list[Evaluation]) -> None:
        """Of the feasible finalists within `FINE_SPREAD` of the best, keep the one whose
        objective is best at the worse of this and `FINE_FACTOR` times the RK4 substeps: at
        tuned optima (rmse below the encoder step) the quantiser turns integration differences
        into a few % of rmse, so a point that is good at one resolution only is not kept.
        Costs `FINE_FACTOR` simulations per fine run, within the budget."""
        assert self.best is not None
        best = self.best
        if not best.feasible:
            return
        seen: set[tuple[tuple[str, float], ...]] = set()
        pool = []
        for e in sorted(finalists, key=lambda e: e.penalised):
            key = tuple(sorted(e.gains.items()))
            if e.feasible and key not in seen and e.penalised <= best.penalised * (1 + FINE_SPREAD):
                seen.add(key)
                pool.append(e)
        n_sc = len(self.obj.scenarios)
        pool = pool[: self._fine_count()]
        if len(pool) < 2 or self.obj.simulations + len(pool) * n_sc * FINE_FACTOR > self.spec.budget.max_simulations:
            return
        base = self.spec.substeps or DEFAULT_SUBSTEPS
        fine = Objective(self.obj.controller, self.obj.scenarios, self.obj.aggregation, self.obj.constraints,
                         FINE_FACTOR * base, self.obj.executor)
        fine.angle_offsets_deg = list(self.obj.angle_offsets_deg)  # closer to converged: conservative
        fine_evals = fine.evaluate([e.gains for e in pool])
        self.obj.simulations += FINE_FACTOR * fine.simulations
        scores = [max(e.penalised, f.penalised) for e, f in zip(pool, fine_evals, strict=True)]
        self.fine_pick = {"candidates": len(pool), "coarse": [e.objective for e in pool],
                          "fine": [f.objective for f in fine_evals]}
        pick = int(np.argmin(scores))
        self._settle(pool[pick])
        self.fine_best = self.best
        self.fine_metrics = fine_evals[pick].metrics
        self._report()

    def _local(self, start_eval: Evaluation, limit: float) -> None:
        """SLSQP over log-gains from `start_eval`, exact gradients, same hard constraints, until
        `limit` simulations; sets `best_local` to the best point it re-checked."""
        self.phase = "local"
        start = start_eval.gains
        names = [n for n, b in self.space.bounds.items() if start.get(n, 0.0) > 0]
        if not names:
            return
        lo = np.log([self.space.bounds[n].low for n in names])
        hi = np.log([self.space.bounds[n].high for n in names])
        x0 = np.clip(np.log([start[n] for n in names]), lo, hi)
        all_names = self.obj.law.all_gains
        idx = [all_names.index(n) for n in names]
        scs = self.obj.scenarios
        margin = self.spec.constraints.angle_margin_deg
        offsets = self.obj.angle_offsets_deg  # the substep gap (`_substep_gap`), per scenario
        cache: dict[bytes, list[tuple[np.ndarray, np.ndarray]]] = {}
        agg = self.spec.aggregation
        # the epigraph's weights: t >= w_k rmse_k (worst: all 1; nominal within r: 1 for the
        # nominal scenarios, then 1/r; several nominal without r: 1, then 0)
        weights = np.ones(len(scs))
        k_nom = agg.nominal_scenarios if agg.kind == "nominal" else 1
        if agg.kind == "nominal" and (agg.worst_within or k_nom > 1):
            weights[k_nom:] = 1.0 / agg.worst_within if agg.worst_within else 0.0
        worst = agg.kind in ("worst", "cvar") or (agg.kind == "nominal" and (bool(agg.worst_within) or k_nom > 1))
        nominal = agg.kind == "nominal" and not worst

        def gains_of(x: np.ndarray) -> dict[str, float]:
            g = dict(start)
            g.update({n: float(v) for n, v in zip(names, np.exp(x), strict=True)})
            return g

        n_sc = len(scs)
        recheck = 2  # candidates re-simulated at the end: SLSQP's last point and its best visited

        def jac_at(x: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
            key = x.tobytes()
            if key not in cache:
                left = min(limit, self.spec.budget.max_simulations) - self.obj.simulations
                if left < (GRADIENT_COST + recheck) * n_sc or self._out_of_budget(1.0):
                    raise BudgetExhausted()
                cache[key] = self.obj.jacobians(gains_of(x))
                self._report()
            return cache[key]

        def rmse_and_grad(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            res = jac_at(x)
            g = np.exp(x)
            vals = np.array([s[0] for s, _ in res])
            grads = np.array([J[0, idx] * g for _, J in res])  # d/dlog g
            return vals, grads

        # variables: x (log gains) [+ t, the epigraph of the worst rmse]
        n = len(names)

        def f(z: np.ndarray) -> float:
            if worst:
                return float(z[n])
            vals = rmse_and_grad(z[:n])[0]
            return float(vals[0] if nominal else vals.mean())

        def df(z: np.ndarray) -> np.ndarray:
            if worst:
                return np.r_[np.zeros(n), 1.0]
            grads = rmse_and_grad(z[:n])[1]
            return grads[0] if nominal else grads.mean(axis=0)

        def cons(z: np.ndarray) -> np.ndarray:
            res = jac_at(z[:n])
            c = []
            for sc, (s, _), w, off in zip(scs, res, weights, offsets, strict=True):
                lim = sc.limits
                c += [lim.max_angle_deg - margin - off - s[1], s[2] - lim.in_place_low_deg, lim.in_place_high_deg - s[2]]
                if worst:
                    c.append(z[n] - w * s[0])
            return np.array(c)

        def dcons(z: np.ndarray) -> np.ndarray:
            res = jac_at(z[:n])
            g = np.exp(z[:n])
            rows = []
            for (_, J), w in zip(res, weights, strict=True):
                dmax, dfin, drmse = J[1, idx] * g, J[2, idx] * g, J[0, idx] * g
                rows += [np.r_[-dmax, [0.0] * worst], np.r_[dfin, [0.0] * worst], np.r_[-dfin, [0.0] * worst]]
                if worst:
                    rows.append(np.r_[-w * drmse, 1.0])
            return np.array(rows)

        def minors(g: Mapping[str, float]) -> tuple[float, ...]:
            return q_minors(g["k1"], g["k2"], g["k3"], g["c1"], g["c2"], self.obj.th1[0])

        absmc = self.obj.controller == "absmc"
        scale = [abs(s) for s in minors(start)] if absmc else []  # the start's minors: constant

        def q_cons(z: np.ndarray) -> np.ndarray:
            if not absmc:
                return np.array([1.0])
            return np.array([m / s for m, s in zip(minors(gains_of(z[:n])), scale, strict=True)])

        z0 = x0 if not worst else np.r_[x0, (weights * rmse_and_grad(x0)[0]).max()]
        bnds = list(zip(lo, hi, strict=True)) + ([(0.0, None)] if worst else [])
        try:
            res = minimize(
                f, z0, jac=df, method="SLSQP", bounds=bnds,
                constraints=[{"type": "ineq", "fun": cons, "jac": dcons}, {"type": "ineq", "fun": q_cons}],
                options={"maxiter": 200, "ftol": 1e-12},
            )
            z_end = res.x
        except BudgetExhausted:
            z_end = None
        # Re-check with the full evaluator (all constraints, incl. u_tv): SLSQP's end point and the
        # visited point with the best objective among those meeting the gradient-side constraints.
        def merit(item: tuple[bytes, list[tuple[np.ndarray, np.ndarray]]]) -> float:
            ok = worst or bool(np.all(cons(np.frombuffer(item[0])) >= -1e-9))
            vals = [s[0] for s, _ in item[1]]
            if agg.kind == "nominal":
                return aggregate(vals, agg) if ok else math.inf
            return float(np.mean(vals)) if ok else math.inf

        visited = sorted(cache.items(), key=merit)[:1]
        tried = [np.frombuffer(k) for k, _ in visited]
        if z_end is not None:
            tried.append(z_end[:n])
        candidates = [gains_of(x) for x in tried][:recheck]
        if candidates:
            evals = self.obj.evaluate(candidates)
            self._consider(evals)
            ok = [e for e in evals if e.feasible]
            self.best_local = min(ok, key=lambda e: e.penalised) if ok else None


def _importances(study: optuna.Study) -> dict[str, float]:
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE and t.user_attrs.get("feasible")]
    if len(done) < 8:
        return {}
    try:
        ev = optuna.importance.PedAnovaImportanceEvaluator()
        imp = optuna.importance.get_param_importances(study, evaluator=ev)
    except Exception as exc:  # importances are a report, never a reason to fail the job
        log.info("importances unavailable: %s", exc)
        return {}
    return {k: round(float(v), 4) for k, v in imp.items()}
