"""Trace a residual to the effect the model lacks.

The engine is independent of how a simulation is made: it gets a
``simulate(effects) -> {trial name: simulated table}`` function (the real one
runs the solver and the post stage, see kneeprep.loop.run) and the measured
trials.  For every candidate effect it

1. measures the sensitivity of the residual to the effect's parameters by
   finite differences about the null values (all candidates' runs are
   independent and go through ``map_fn``, e.g. a process pool);
2. estimates, from that linearisation, the parameters and the fraction of the
   residual the effect can explain;
3. refits the strongest candidates nonlinearly (bounded least squares on the
   fitting trials) and judges them on the held-out trials, with a BIC penalty
   for every added parameter;

then adds the best effect if it really explains the data (held-out error falls
and BIC improves), and repeats with what is left until the residual is at the
noise level or nothing explains it.

Residuals are normalised by the measurement noise of their unit (deg or mm),
so that angles and translations can be pooled.
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import least_squares

from .effects import Effect, apply_output_effects
from .residuals import align, dof_unit, residual_table, stats


@dataclass
class Trial:
    name: str
    table: dict[str, np.ndarray]
    role: str = "fit"  # or "holdout"
    align_by: str = "time_s"
    dofs: tuple[str, ...] | None = None
    window: tuple[float, float] | None = None  # only frames with align_by in [a, b] (phase hold-out)

    def measured(self) -> dict[str, np.ndarray]:
        if self.window is None:
            return self.table
        x = np.asarray(self.table[self.align_by], float)
        m = (x >= self.window[0]) & (x <= self.window[1])
        return {k: np.asarray(v)[m] for k, v in self.table.items()}


@dataclass
class LoopSettings:
    noise_deg: float = 0.5
    noise_mm: float = 0.3
    noise_level: float = 1.3      # stop when normalised RMS of the fit residual is below this
    top_k: int = 3                # candidates refit nonlinearly per round
    max_effects: int = 3
    min_holdout_gain: float = 0.10  # added effect must cut held-out normalised RSS by this fraction
    max_nfev: int = 40            # simulations per nonlinear refit of a model effect at most (FD Jacobian included)


@dataclass
class Candidate:
    effect: Effect
    linear_params: np.ndarray
    linear_explained: float
    fitted_params: np.ndarray | None = None
    fit_explained: float | None = None
    holdout_explained: float | None = None
    bic_change: float | None = None
    evidence: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        e = self.effect
        d = {"effect": e.name, "target": e.target, "kind": e.kind, "discrete": e.discrete, "n_params": e.n_params,
             "params": {p.name: {"unit": p.unit, "prior": [p.lo, p.hi]} for p in e.params},
             "linear_estimate": dict(zip([p.name for p in e.params], map(float, self.linear_params))),
             "explained_fraction": float(self.linear_explained)}
        if self.fitted_params is not None:
            d["fitted"] = dict(zip([p.name for p in e.params], map(float, self.fitted_params)))
            d["fit_explained_fraction"] = float(self.fit_explained)
            d["holdout_explained_fraction"] = None if self.holdout_explained is None else float(self.holdout_explained)
            d["bic_change"] = float(self.bic_change)
        d["evidence"] = self.evidence
        return d


def residual_vector(sim: dict[str, dict], trials: list[Trial], settings: LoopSettings,
                    n_expected: int | None = None) -> np.ndarray:
    if isinstance(sim, SimulationFailed):
        if n_expected is None:
            raise RuntimeError(f"the base simulation failed: {sim.message}")
        return np.full(n_expected, 1e3)
    parts = []
    for t in trials:
        _, s_on, m_on = align(sim[t.name], t.measured(), by=t.align_by, dofs=t.dofs, trial=t.name)
        for d, r in residual_table(s_on, m_on).items():
            scale = settings.noise_deg if dof_unit(d) == "deg" else settings.noise_mm
            parts.append(r / scale)
    return np.concatenate(parts) if parts else np.zeros(0)


def trial_stats(sim: dict[str, dict], trials: list[Trial]) -> dict:
    out = {}
    for t in trials:
        _, s_on, m_on = align(sim[t.name], t.measured(), by=t.align_by, dofs=t.dofs, trial=t.name)
        out[t.name] = {"role": t.role, "dofs": {d: stats(r).as_dict() for d, r in residual_table(s_on, m_on).items()}}
    return out


class _BudgetSpent(Exception):
    """A refit used its simulation budget (LoopSettings.max_nfev)."""


def _bic(rss: float, n: int, p: int) -> float:
    return n * np.log(max(rss, 1e-300) / n) + p * np.log(n)


class SimulationFailed(dict):
    """Stands in for a simulation that raised; residual_vector turns it into a
    large penalty so that fits move away from parameters the model cannot run."""

    def __init__(self, message: str):
        super().__init__()
        self.message = message


@dataclass
class _Safe:
    simulate: Callable

    def __call__(self, effects):
        try:
            return self.simulate(effects)
        except Exception as e:  # noqa: BLE001 - reported as evidence, never hidden
            return SimulationFailed(f"{type(e).__name__}: {e}")


class _Evaluator:
    """Runs simulations through ``map_fn`` and caches them by the set of *model*
    effects; output effects (measurement artefacts) are applied to the cached
    tables, so fitting them costs no simulation."""

    def __init__(self, simulate: Callable, map_fn: Callable | None):
        self.simulate = simulate
        self.map_fn = map_fn or (lambda f, xs: list(map(f, xs)))
        self.n_runs = 0
        self._cache: dict = {}
        self._lock = threading.Lock()

    @staticmethod
    def _key(model_effects) -> tuple:
        return tuple((e.key, tuple(np.round(np.asarray(v, float), 12))) for e, v in model_effects)

    def many(self, effect_sets: list[list[tuple[Effect, np.ndarray]]]) -> list[dict]:
        split = [([(e, v) for e, v in es if e.kind == "model"], [(e, v) for e, v in es if e.kind != "model"])
                 for es in effect_sets]
        todo: dict[tuple, list] = {}
        for model_eff, _ in split:
            k = self._key(model_eff)
            if k not in self._cache and k not in todo:
                todo[k] = model_eff
        if todo:
            results = list(self.map_fn(_Safe(self.simulate), list(todo.values())))
            with self._lock:
                self.n_runs += len(todo)
                self._cache.update(zip(todo.keys(), results))
        out = []
        for model_eff, out_eff in split:
            sim = self._cache[self._key(model_eff)]
            if out_eff and not isinstance(sim, SimulationFailed):
                sim = {t: apply_output_effects(tab, out_eff) for t, tab in sim.items()}
            out.append(sim)
        return out

    def seed(self, model_effects, sim: dict) -> None:
        """Store a simulation made elsewhere (counted as a run)."""
        with self._lock:
            self._cache[self._key(model_effects)] = sim
            self.n_runs += 1

    def one(self, effects):
        return self.many([effects])[0]


def diagnose(simulate: Callable[[list], dict], trials: list[Trial], candidates: list[Effect],
             settings: LoopSettings | None = None, map_fn: Callable | None = None,
             progress: Callable[[str], None] | None = None, base_sim: dict | None = None) -> dict:
    """Rank the candidates, add the effects the data call for, report before/after.

    ``base_sim``: the simulation without effects (``simulate([])``) when the caller has
    it already (it is then not run again; it counts in ``n_simulations``).

    Returns a dict with keys ``rounds`` (per round: ranked candidates), ``effects_added``
    (list of {name, target, params}), ``before`` and ``after`` (trial_stats),
    ``n_simulations``.
    """
    st = settings or LoopSettings()
    say = progress or (lambda s: None)
    fit = [t for t in trials if t.role == "fit"]
    hold = [t for t in trials if t.role == "holdout"]
    if not fit:
        raise ValueError("diagnose: at least one trial must have role 'fit'")
    ev = _Evaluator(simulate, map_fn)
    if base_sim is not None:
        ev.seed([], base_sim)
    added: list[tuple[Effect, np.ndarray]] = []
    base_sim = ev.one([])
    before = trial_stats(base_sim, trials)
    rounds = []
    remaining = list(candidates)
    cur_sim = base_sim
    while remaining and len(added) < st.max_effects:
        r0 = residual_vector(cur_sim, fit, st)
        n = r0.size
        rss0 = float(r0 @ r0)
        norm_rms = float(np.sqrt(rss0 / n))
        h0 = residual_vector(cur_sim, hold, st) if hold else None
        say(f"round {len(rounds) + 1}: normalised fit RMS {norm_rms:.2f}")
        if norm_rms <= st.noise_level:
            rounds.append({"normalised_rms": norm_rms, "stopped": "residual at the noise level", "candidates": []})
            break
        # 1. finite-difference sensitivities, all candidates in one parallel batch; a discrete
        #    effect is run switched on at its start values and the differences taken from there
        jobs, index = [], []
        for ci, eff in enumerate(remaining):
            x0 = eff.start_values()
            lo, hi = eff.bounds()
            if eff.discrete:
                jobs.append(added + [(eff, x0)])
                index.append((ci, -1, 0.0))
            for pi, p in enumerate(eff.params):
                h = p.fd_step()
                if x0[pi] + h > hi[pi]:
                    h = -h
                x = x0.copy()
                x[pi] += h
                jobs.append(added + [(eff, x)])
                index.append((ci, pi, h))
        sims = ev.many(jobs)
        J = {ci: np.zeros((n, len(e.params))) for ci, e in enumerate(remaining)}
        r_at = {ci: r0 for ci in range(len(remaining))}  # residual where the linearisation is taken
        failed: dict[int, str] = {}
        for (ci, pi, h), sim in zip(index, sims):
            if pi < 0:
                if isinstance(sim, SimulationFailed):
                    failed[ci] = sim.message
                else:
                    r_at[ci] = residual_vector(sim, fit, st)
        for (ci, pi, h), sim in zip(index, sims):
            if pi < 0 or ci in failed:
                continue
            if isinstance(sim, SimulationFailed):
                failed[ci] = sim.message
                continue
            J[ci][:, pi] = (residual_vector(sim, fit, st) - r_at[ci]) / h
        cands = []
        for ci, eff in enumerate(remaining):
            A = J[ci]
            rb = r_at[ci]
            lo, hi = eff.bounds()
            x0 = eff.start_values()
            if ci in failed:
                cands.append(Candidate(eff, x0, 0.0, evidence={"simulation_failed": failed[ci]}))
                continue
            if not np.any(A) and not eff.discrete:
                cands.append(Candidate(eff, x0, 0.0, evidence={"sensitivity_norm": 0.0}))
                continue
            dp = np.linalg.lstsq(A, -rb, rcond=None)[0] if np.any(A) else np.zeros(len(x0))
            xl = np.clip(x0 + dp, lo, hi)
            rl = rb + A @ (xl - x0)
            frac = 1.0 - float(rl @ rl) / rss0
            cands.append(Candidate(eff, xl, frac, evidence={"sensitivity_norm": float(np.linalg.norm(A)),
                                                            "dofs": list(eff.acts_on)}))
        cands.sort(key=lambda c: -c.linear_explained)
        # 2. nonlinear refit of the strongest (each refit in its own thread; their
        #    simulations share the evaluator's pool and cache)
        def refit(c: Candidate) -> None:
            eff = c.effect
            lo, hi = eff.bounds()
            span = hi - lo
            x_start = np.clip(c.linear_params, lo + 1e-9 * span, hi - 1e-9 * span)

            if not eff.params:   # a discrete effect with nothing to fit: switched on as it is
                x_fit = np.zeros(0)
                r = residual_vector(ev.one(added + [(eff, x_fit)]), fit, st, n_expected=n)
                _judge(c, x_fit, float(r @ r))
                return
            # budget: simulations of this refit at most (finite-difference Jacobian calls
            # included); output effects cost no simulation
            budget = st.max_nfev if eff.kind == "model" else 100 * (len(eff.params) + 1)
            calls, best, failures = [0], [x_start, np.inf], []

            def fun(x):
                if calls[0] >= budget:
                    raise _BudgetSpent
                calls[0] += 1
                sim = ev.one(added + [(eff, x)])
                if isinstance(sim, SimulationFailed):
                    failures.append(sim.message)
                r = residual_vector(sim, fit, st, n_expected=n)
                if float(r @ r) < best[1]:
                    best[:] = [np.array(x, float), float(r @ r)]
                return r

            # a linear estimate the model cannot run at: halve the step from the start values
            # (up to 3 times) so that the refit starts where the simulation works
            x_ref = eff.start_values()
            try:
                for _ in range(3):
                    sim0 = ev.one(added + [(eff, x_start)])
                    if not isinstance(sim0, SimulationFailed):
                        break
                    calls[0] += 1
                    failures.append(sim0.message)
                    x_start = np.clip(x_ref + 0.5 * (x_start - x_ref), lo + 1e-9 * span, hi - 1e-9 * span)
                if calls[0] >= budget:
                    raise _BudgetSpent
                sol = least_squares(fun, x_start, bounds=(lo, hi), x_scale=span, diff_step=0.02,
                                    max_nfev=budget)
                x_fit, rss = sol.x, float(sol.fun @ sol.fun)
            except _BudgetSpent:
                x_fit, rss = best
            c.evidence["refit_simulations"] = calls[0]
            if failures:
                c.evidence["refit_failed_simulations"] = {"count": len(failures), "last": failures[-1]}
                if len(failures) >= calls[0]:   # the model ran nowhere in the refit: no fit to judge
                    return
            _judge(c, x_fit, rss)

        def _judge(c: Candidate, x_fit: np.ndarray, rss: float) -> None:
            eff = c.effect
            c.fitted_params = x_fit
            c.fit_explained = 1.0 - rss / rss0
            p_added = sum(e.n_params for e, _ in added)
            c.bic_change = _bic(rss, n, p_added + eff.n_params) - _bic(rss0, n, p_added)
            if hold:
                h1 = residual_vector(ev.one(added + [(eff, x_fit)]), hold, st, n_expected=h0.size)
                c.holdout_explained = 1.0 - float(h1 @ h1) / float(h0 @ h0)

        strongest = [c for c in cands[: st.top_k] if c.linear_explained > 0]
        if strongest:
            with ThreadPoolExecutor(len(strongest)) as tp:
                list(tp.map(refit, strongest))
        fitted = [c for c in cands if c.fitted_params is not None]
        fitted.sort(key=lambda c: -(c.holdout_explained if c.holdout_explained is not None else c.fit_explained))
        ranked = fitted + [c for c in cands if c.fitted_params is None]
        rounds.append({"normalised_rms": norm_rms, "candidates": [c.as_dict() for c in ranked]})
        best = fitted[0] if fitted else None
        gain = None if best is None else (best.holdout_explained if hold else best.fit_explained)
        if best is None or best.bic_change >= 0 or gain is None or gain < st.min_holdout_gain:
            rounds[-1]["stopped"] = "no candidate explains the residual beyond the parameter penalty"
            break
        added.append((best.effect, best.fitted_params))
        remaining = [e for e in remaining if e.key != best.effect.key]
        cur_sim = ev.one(added)
        say(f"added {best.effect.key} {dict(zip([p.name for p in best.effect.params], np.round(best.fitted_params, 4)))}")
    after = trial_stats(cur_sim, trials)
    return {
        "rounds": rounds,
        "effects_added": [{"name": e.name, "target": e.target, "kind": e.kind, "discrete": e.discrete,
                           "params": dict(zip([p.name for p in e.params], map(float, v))),
                           "units": {p.name: p.unit for p in e.params}} for e, v in added],
        "before": before, "after": after, "n_simulations": ev.n_runs,
        "settings": st.__dict__,
        "_added": added,
        "_base_sim": base_sim,
        "_final_sim": cur_sim,
    }
