"""Run a Model with the bundled explicit solver -> Results.

``run_model(model, out_dir=None, progress=True, **options)`` compiles the
model (state.py), then runs its steps in order.  Within a step the increment
is the stable one (timestep.py, or the fixed ``dt`` option); the run is split
into chunks of one output interval, each advanced by one compiled loop
(integrate.run_chunk) for rigid-only models, or by a Python loop that adds the
hex element forces (kneeprep.solver.hex) to the compiled force terms.

Failure handling: NaN, a runaway energy balance, an inverted hex element or an
unstable user time step stop the run with SolverError naming the step, the
time and the body / element; the frames written so far are kept
(``Results.complete = False``, written to ``out_dir/results.h5`` when given)
and attached to the exception as ``err.results``.
"""
from __future__ import annotations

import math
import time as _time
from pathlib import Path

import numpy as np

from ..errors import SolverError
from ..model.model import Model
from ..model.results import Results
from .contact import OUT_AREA, OUT_FX, OUT_FZ, OUT_OMEGA2, OUT_PA, OUT_PAX, OUT_PAZ
from .integrate import (E_DAMP, E_FRIC, E_KIN, E_MASS, E_UCON, E_UHEX, E_USPR, E_WEXT, advance, balance,
                        compute_forces, energy_scale, finish, init_half, run_chunk, runaway, _kick_energy, _kinetic)
from .params import SolverParams
from .state import Compiled, body_poses, compile_model
from .timestep import critical_dt, stable_step


class _Recorder:
    def __init__(self, comp: Compiled):
        self.comp = comp
        self.time, self.step = [], []
        self.poses, self.sf, self.sl = [], [], []
        self.cf, self.ca, self.cc = [], [], []
        self.lv, self.af = [], []
        self.hex = {p.name: [] for p in comp.hex_parts}
        self.energy = {k: [] for k in ("kinetic", "internal", "external_work", "contact", "damping",
                                       "friction", "mass_scaling", "balance")}
        self.contact_peak = np.zeros(len(comp.model.contacts))
        self.wall = 0.0

    def record(self, t: float, step: int):
        t0 = _time.perf_counter()
        self._record(t, step)
        self.wall += _time.perf_counter() - t0

    def _record(self, t: float, step: int):
        c = self.comp
        st = c.state
        self.time.append(t)
        self.step.append(step)
        self.poses.append(body_poses(c))
        self.sf.append(c.springs.force.copy())
        self.sl.append(c.springs.length.copy())
        out = c.contacts.out
        self.cf.append(out[:, OUT_FX:OUT_FZ + 1].copy())
        self.ca.append(out[:, OUT_AREA].copy())
        pa = out[:, OUT_PA]
        cop = np.full((len(pa), 3), np.nan)
        ok = pa > 0
        cop[ok] = out[ok, OUT_PAX:OUT_PAZ + 1] / pa[ok, None]
        self.cc.append(cop)
        self.lv.append(c.loads.value.copy())
        kinds = c.loads.kind
        af = np.where(kinds == 4, c.loads.force, np.nan)
        self.af.append(af)
        for p in c.hex_parts:
            self.hex[p.name].append(st.xn[p.offset:p.offset + p.n].copy())
        E = st.Es
        self.energy["kinetic"].append(E[E_KIN])
        self.energy["internal"].append(E[E_USPR] + E[E_UHEX])
        self.energy["external_work"].append(E[E_WEXT])
        self.energy["contact"].append(E[E_UCON])
        self.energy["damping"].append(E[E_DAMP])
        self.energy["friction"].append(E[E_FRIC])
        self.energy["mass_scaling"].append(E[E_MASS])
        self.energy["balance"].append(balance(E))

    def results(self, complete: bool, message: str, meta: dict, added_mass: float) -> Results:
        c = self.comp
        m = c.model
        n = len(self.time)
        nb, ns, nc, nl = len(c.body_names), len(m.springs), len(m.contacts), len(m.loads)

        def stack(lst, shape):
            return np.asarray(lst, float).reshape((n,) + shape) if n else np.zeros((0,) + shape)

        energy = {k: np.asarray(v, float) for k, v in self.energy.items()}
        energy["mass_scaling_added_mass"] = np.full(n, added_mass)
        return Results(
            time=np.asarray(self.time, float), step=np.asarray(self.step, np.int64),
            step_names=[s.name for s in m.steps], body_names=list(c.body_names),
            body_poses=stack(self.poses, (nb, 4, 4)),
            spring_names=[s.name for s in m.springs], spring_structures=[s.structure for s in m.springs],
            spring_forces=stack(self.sf, (ns,)), spring_lengths=stack(self.sl, (ns,)),
            contact_names=[p.name for p in m.contacts], contact_force=stack(self.cf, (nc, 3)),
            contact_area=stack(self.ca, (nc,)), contact_cop=stack(self.cc, (nc, 3)),
            load_names=[L.name for L in m.loads], load_values=stack(self.lv, (nl,)),
            actuator_forces=stack(self.af, (nl,)),
            hex_positions={k: np.asarray(v, float) for k, v in self.hex.items()},
            energy=energy, complete=complete, message=message, meta={k: str(v) for k, v in meta.items()})


def _hex_forces(comp: Compiled, dt: float) -> None:
    """Add hex element forces to state.fn; update hex energy and dissipation."""
    from . import hex as hexmod
    st = comp.state
    Uh = 0.0
    for p in comp.hex_parts:
        sl = slice(p.offset, p.offset + p.n)
        f = np.zeros((p.n, 3))
        Uh += hexmod.internal_forces(p.data, np.ascontiguousarray(st.xn[sl]),
                                     np.ascontiguousarray(st.vn[sl]), f)
        st.fn[sl] += f
        st.E[E_DAMP] += float(p.data.energies[2]) * dt
    st.E[E_UHEX] = Uh


def _blame(comp: Compiled) -> str:
    """Name the body or node with a non-finite or the largest velocity."""
    st = comp.state
    worst, name = -1.0, "?"
    for b, nm in enumerate(comp.body_names):
        if comp.fixed[b]:
            continue
        val = float(np.abs(np.concatenate([st.v[b], st.pi[b] / comp.bodies.Ip[b], st.c[b]])).max())
        if not np.isfinite(val):
            return f"body {nm!r} (non-finite state)"
        if val > worst:
            worst, name = val, f"body {nm!r} (|v| or |omega| up to {val:.3g})"
    for p in comp.hex_parts:
        vv = st.vn[p.offset:p.offset + p.n]
        bad = ~np.isfinite(vv).all(axis=1)
        if bad.any():
            return f"hex body {p.name!r} node {int(np.nonzero(bad)[0][0])} (non-finite state)"
        sp = np.linalg.norm(vv, axis=1)
        if len(sp) and sp.max() > worst:
            j = int(np.argmax(sp))
            worst, name = float(sp[j]), f"hex body {p.name!r} node {j} (|v| = {sp[j]:.3g} mm/s)"
    return name


def run_model(model: Model, out_dir: str | Path | None = None, progress: bool = True,
              params: SolverParams | None = None, setup=None, on_frame=None, **options) -> Results:
    """Run all steps of ``model``.

    Parameters
    ----------
    model : kneeprep.model.model.Model
    out_dir : if given, write ``results.h5`` (and a VTU/PVD series when
        params.write_vtk) there, also after a failure (complete=False).
    progress : show a rich progress bar.
    params : SolverParams; ``**options`` override its fields (e.g. dt=1e-5).
    setup : optional ``setup(compiled)`` called before the first increment
        (e.g. to set initial velocities in ``compiled.state``).
    on_frame : optional ``on_frame(compiled, t)`` called at every output frame.

    Returns
    -------
    Results (kneeprep.model.results); ``meta`` holds per-step dt, the
    controlling term, added mass, wall times; ``message`` holds warnings.

    Raises
    ------
    SolverError on bad input or a failed run (``err.results`` = partial results).
    """
    params = (params or SolverParams()).model_copy(update=options) if options else (params or SolverParams())
    if options:
        params = SolverParams(**params.model_dump())   # re-validate
    wall0 = _time.perf_counter()
    comp = compile_model(model, params)
    if setup is not None:
        setup(comp)
    t_compile = _time.perf_counter() - wall0
    rec = _Recorder(comp)
    st = comp.state
    cp = comp.contacts
    meta: dict[str, object] = {"solver": "kneeprep explicit central difference", "compile_s": f"{t_compile:.3f}"}
    warnings: list[str] = []
    total = model.total_time()
    t = 0.0
    bal0 = 0.0
    e0 = 0.0
    sf = min(params.safety_factor, 0.95)
    lim_factor = (1.0 + params.energy_tolerance) / (1.0 - sf * sf)
    gravity = comp.gravity
    v_reg = params.friction_velocity
    has_hex = bool(comp.hex_parts)
    n_inc = 0
    added = 0.0
    wall_loop = 0.0
    cpu_loop = 0.0

    prog = None
    if progress:
        try:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
            prog = Progress(TextColumn("[bold]{task.fields[step]}"), BarColumn(),
                            TextColumn("t={task.completed:.4f}/{task.total:.4f} s"),
                            TextColumn("dt={task.fields[dt]}"), TextColumn("{task.fields[info]}"),
                            TimeElapsedColumn(), TimeRemainingColumn(), transient=False)
            prog.start()
            task = prog.add_task("solve", total=total, step="", dt="", info="")
        except Exception:   # pragma: no cover - rich missing or no terminal
            prog = None

    def fail(msg: str) -> SolverError:
        res = rec.results(False, msg, meta, added)
        if out_dir is not None:
            _write_outputs(res, model, out_dir, params)
        err = SolverError(msg)
        err.results = res
        return err

    try:
        # forces at t = 0 (reference pose, at rest)
        compute_forces(0.0, 0.0, 0.0, comp.bodies, st, comp.springs, cp, comp.loads, comp.nodes, gravity, v_reg)
        if has_hex:
            _hex_forces(comp, 0.0)
        for si, step in enumerate(model.steps):
            comp.loads.active[:] = [(not L.steps) or (step.name in L.steps) for L in model.loads]
            K0 = _kinetic(comp.bodies.inv_m, comp.bodies.Ip, st.v, st.pi, comp.nodes.inv_m, st.vn)
            sdt = stable_step(comp, target_dt=step.target_dt, fixed_dt=params.dt, step_name=step.name,
                              check=params.check_dt, mass_damping=step.damping)
            K1 = _kinetic(comp.bodies.inv_m, comp.bodies.Ip, st.v, st.pi, comp.nodes.inv_m, st.vn)
            st.E[E_MASS] += K1 - K0
            added = sdt.added_mass
            dt = sdt.dt
            meta[f"step.{step.name}.dt"] = f"{dt:.6g}"
            meta[f"step.{step.name}.dt_stable"] = f"{sdt.dt_stable:.6g}"
            meta[f"step.{step.name}.controlling"] = sdt.controlling
            meta[f"step.{step.name}.added_mass_tonne"] = f"{sdt.added_mass:.6g}"
            if sdt.scaled:
                meta[f"step.{step.name}.mass_scaled"] = "; ".join(sdt.scaled)
            if si == 0:
                st.E[E_KIN] = _kinetic(comp.bodies.inv_m, comp.bodies.Ip, st.v, st.pi, comp.nodes.inv_m, st.vn)
                st.Es[:] = st.E
                rec.record(0.0, 0)
                if on_frame is not None:
                    on_frame(comp, 0.0)
                bal0 = balance(st.E)
            dts_used = [dt]
            t_end = t + step.duration
            nsteps_est = step.duration / dt
            if n_inc + nsteps_est > params.max_steps:
                raise fail(f"step {step.name!r}: needs ~{nsteps_est:.3g} increments of {dt:.3g} s, "
                           f"more than max_steps={params.max_steps} (use mass scaling / target_dt)")
            n_out = max(1, int(math.ceil(step.duration / step.output_interval - 1e-9)))
            for k in range(n_out):
                t_chunk_end = t_end if k == n_out - 1 else t + (t_end - t) / (n_out - k)
                while t < t_chunk_end - 1e-15 * max(1.0, t_end):
                    span = t_chunk_end - t
                    nst = max(1, int(math.ceil(span / dt - 1e-9)))
                    dtc = span / nst
                    # largest omega^2 central differences take at dtc with damping rate beta
                    # (inverse of timestep.critical_dt): 4/dt^2 - 2 beta/dt
                    om2_lim = 0.9 * (4.0 / dtc ** 2 - 2.0 * sdt.beta_static / dtc) - sdt.omega2_static
                    if n_inc == 0:
                        e0 = st.E[E_KIN] + st.E[E_USPR] + st.E[E_UCON] + st.E[E_UHEX]
                        # leapfrog-consistent kinetic energy at t = 0 for the first increment
                        st.E[E_KIN] -= _kick_energy(0.5 * dtc, comp.bodies.inv_m, comp.bodies.Ip, st.Rp,
                                                    st.F, st.T, comp.nodes.inv_m, st.fn)
                        init_half(dtc, comp.bodies, st, comp.nodes)
                        st.Es[:] = st.E
                        bal0 = balance(st.E)
                        rec.energy["kinetic"][0] = st.E[E_KIN]
                        rec.energy["balance"][0] = bal0
                    tl0 = _time.perf_counter()
                    tc0 = _time.process_time()
                    if has_hex:
                        done, status, peak = _python_chunk(comp, nst, t, dtc, step.damping, gravity, v_reg,
                                                           params, bal0, e0, lim_factor, om2_lim)
                    else:
                        done, status, peak = run_chunk(nst, t, dtc, step.damping, comp.bodies, st, comp.springs,
                                                       cp, comp.loads, comp.nodes, gravity, v_reg,
                                                       params.check_interval, bal0, e0, params.energy_tolerance,
                                                       lim_factor, params.energy_floor,
                                                       max(om2_lim, 0.0) if len(cp.master) else np.inf, _sweeps(comp))
                    wall_loop += _time.perf_counter() - tl0
                    cpu_loop += _time.process_time() - tc0
                    n_inc += done
                    t = t + done * dtc if done < nst else t_chunk_end
                    if len(cp.master):
                        rec.contact_peak = np.maximum(rec.contact_peak, np.abs(cp.out[:, OUT_PA]))
                    if status == 1:
                        raise fail(f"step {step.name!r}, t = {t:.6g} s (increment {n_inc}): NaN in the state, "
                                   f"at {_blame(comp)}")
                    if status == 2:
                        b = balance(st.Es)
                        raise fail(f"step {step.name!r}, t = {t:.6g} s (increment {n_inc}): runaway energy "
                                   f"(balance error {b - bal0:.4g} N mm, largest energy term "
                                   f"{energy_scale(st.Es):.4g} N mm, work in {abs(bal0) + abs(st.E[E_WEXT]):.4g} N mm), "
                                   f"at {_blame(comp)}")
                    if status == 0 and params.adaptive_dt and len(cp.master) and done >= 20:
                        # step from the measured contact stiffness (x2 margin), within the
                        # contact-free stable step, max_dt and the mass-scaling target
                        dt_meas = params.safety_factor * critical_dt(sdt.omega2_static + 2.0 * peak + 1e-300,
                                                                     sdt.beta_static)
                        dt = min(sdt.dt_free, dt_meas)
                        if step.target_dt > 0:
                            dt = min(dt, max(step.target_dt, sdt.dt))
                        if params.dt > 0:
                            dt = params.dt
                        dts_used.append(dt)
                    if status == 3:
                        # measured contact stiffness above what dt allows: reduce dt
                        om2 = sdt.omega2_static + 1.5 * peak
                        new_dt = params.safety_factor * critical_dt(om2, sdt.beta_static)
                        q = int(np.argmax(cp.out[:, OUT_OMEGA2]))
                        note = (f"step {step.name!r} t={t:.5g}: dt {dtc:.3g} -> {new_dt:.3g} s "
                                f"(contact {model.contacts[q].name!r} stiffer than estimated)")
                        warnings.append(note)
                        dt = new_dt
                        meta[f"step.{step.name}.dt"] = f"{dt:.6g}"
                        if step.target_dt > 0:
                            meta[f"step.{step.name}.note"] = "contact reduced dt below target_dt"
                if dts_used:
                    meta[f"step.{step.name}.dt_range"] = f"{min(dts_used):.4g}..{max(dts_used):.4g}"
                if prog is not None:
                    prog.update(task, completed=min(t, total), step=step.name, dt=f"{dt:.2e}",
                                info=f"KE={st.Es[E_KIN]:.3g} W={st.Es[E_WEXT]:.3g}")
                rec.record(t, si)
                if on_frame is not None:
                    on_frame(comp, t)
        # contact pairs that never touched
        for q, pair in enumerate(model.contacts):
            if rec.contact_peak[q] <= 0.0:
                warnings.append(f"contact pair {pair.name!r}: surfaces never met")
        meta["increments"] = n_inc
        meta["wall_loop_s"] = f"{wall_loop:.3f}"
        meta["cpu_loop_s"] = f"{cpu_loop:.3f}"
        meta["wall_output_s"] = f"{rec.wall:.3f}"
        meta["wall_s"] = f"{_time.perf_counter() - wall0:.3f}"
        meta["energy_balance_error"] = f"{balance(st.Es) - bal0:.6g}"
        if warnings:
            meta["warnings"] = " | ".join(warnings)
        res = rec.results(True, "; ".join(warnings), meta, added)
        if out_dir is not None:
            _write_outputs(res, model, out_dir, params)
        return res
    except SolverError as e:
        if getattr(e, "results", None) is None:
            raise fail(f"t = {t:.6g} s: {e}") from None
        raise
    finally:
        if prog is not None:
            prog.stop()


def _sweeps(comp: Compiled) -> int:
    """Gauss-Seidel sweeps of the control projection: 0 without active
    controls, 1 for one, params.control_sweeps for several."""
    ld = comp.loads
    n = int(np.sum((ld.kind >= 2) & ld.active))
    return 0 if n == 0 else (1 if n == 1 else comp.params.control_sweeps)


def _python_chunk(comp: Compiled, nsteps, t0, dt, alpha, gravity, v_reg, params, bal0, e0, lim_factor,
                  om2_lim):
    """Python-level loop for models with hex bodies (same scheme as run_chunk)."""
    st, bd, cp = comp.state, comp.bodies, comp.contacts
    peak = 0.0
    sweeps = _sweeps(comp)
    for n in range(nsteps):
        t = t0 + (n + 1) * dt
        advance(dt, t, bd, st, comp.nodes, comp.loads, sweeps)
        compute_forces(t, dt, alpha, bd, st, comp.springs, cp, comp.loads, comp.nodes, gravity, v_reg)
        try:
            _hex_forces(comp, dt)
        except SolverError as e:
            raise SolverError(f"t = {t:.6g} s: {e}") from None
        finish(dt, bd, st, comp.nodes)
        if len(cp.master):
            peak = max(peak, float(cp.out[:, OUT_OMEGA2].sum()))
            if peak > om2_lim:
                return n + 1, 3, peak
        if (n + 1) % params.check_interval == 0 or n == nsteps - 1:
            b = balance(st.Es)
            if not np.isfinite(b) or not np.isfinite(st.xn).all() or not np.isfinite(st.c).all():
                return n + 1, 1, peak
            if runaway(st.Es, bal0, e0, params.energy_tolerance, lim_factor, params.energy_floor):
                return n + 1, 2, peak
    return nsteps, 0, peak


def _write_outputs(res: Results, model: Model, out_dir, params: SolverParams) -> None:
    from .results_io import write_results
    out_dir = Path(out_dir)
    write_results(res, out_dir / "results.h5")
    if params.write_vtk:
        from .vtk_out import write_series
        write_series(model, res, out_dir / "series", max_frames=params.vtk_max_frames)


def solve_deck(kdeck_path: str | Path, out_dir: str | Path, progress: bool = True, **options) -> Results:
    """Read a native deck (kneeprep.formats.native.read_kdeck), run it, write
    ``out_dir/results.h5`` (+ VTU/PVD series).  Returns the Results."""
    from ..formats.native import read_kdeck
    model = read_kdeck(kdeck_path)
    return run_model(model, out_dir=out_dir, progress=progress, **options)
