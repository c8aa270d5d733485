"""Knee-simulator gait with a calibrated quadriceps excursion (the rig's flexion controller).

In the Kansas-type rig the quadriceps actuator is run by a controller that makes knee flexion
follow the profile; the first study (REFERENCE.md) mirrored that by prescribing the quadriceps
excursion "so the flexion profile is matched".  :func:`calibrate_excursion` finds that
excursion for one model: it runs the rig chain (:func:`kneeprep.model.loads.gait_case`) with
knee flexion held to the profile (``flexion_control='prescribed'``) and adjusts the excursion
until the flexion constraint's moment, i.e. the part of the knee's flexion moment that the
quadriceps did not carry, is ~0 over the cycle:

0. seating run: the quadriceps is a constant tension ``seat_force`` on the patella (towards its
   femoral end, reacting on the femur); its length L0(t) gives the first excursion
   ``L_ref - L0(t)`` plus the correction of step 1 (the slack of the patellar mechanism is thus
   taken up from the start);
1. each further run k uses the excursion actuator and updates, per profile row,
   ``exc += -relax M_k / G`` where M_k [N mm] is the flexion-constraint moment on the tibia
   (+ flexing) smoothed over ``smooth`` frames (and 3 profile rows) and G [N mm/mm] the moment
   change per mm of quadriceps shortening: ``gain`` at first, then per row the secant of the
   last two runs, bounded to [g/3, 3 g] around their least-squares slope g over all rows and
   smoothed over 5 rows (raw row-wise secants were too noisy and diverged; one scalar was too
   slow where the patellar mechanism is stiffer, in swing).

Optionally (``swing_window``) the rows of late swing hand the flexion moment to the ankle
flexion torque instead, with the quadriceps driven to a low tone: the rig analogue of the
inertial extension of the shank against the hamstrings while the quadriceps is silent, which the
PCL sweeps of the second study depend on (kneeprep.experiments.sweeps.rig_gait_case).

The result (:class:`GaitCalibration`) holds the excursion per profile row, the moment residual
per iteration and the last run; the calibrated case is an ordinary GaitCase with a profile that
has a ``quad_excursion_mm`` column (:func:`write_profile`).  :class:`CalibratedGaitCase` does all
of it inside ``build`` so that experiment runners and sweeps can use it per condition.
"""
from __future__ import annotations

import copy
import csv
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import KneeprepError
from ..model.model import Load, Model

PROFILE_COLUMNS = ["percent", "flexion_deg", "hip_vertical_N", "ankle_flexion_Nm", "ankle_ie_Nm", "ankle_ml_N"]


@dataclass
class GaitCalibration:
    """percent (k,), excursion_mm (k,) per profile row; residual_Nm: RMS over the profile rows of
    the flexion-constraint moment (smoothed over ``smooth`` frames) per run [N m] (run 0 = the
    seating run when there is one); peak_residual_Nm: its largest magnitude; frame_rms_Nm: RMS
    of the unsmoothed moment over the gait frames (includes the ringing of the bones);
    model / results / controls of the last run (controls: load name -> (n,) constraint force)."""
    percent: np.ndarray
    excursion_mm: np.ndarray
    residual_Nm: list[float] = field(default_factory=list)
    peak_residual_Nm: list[float] = field(default_factory=list)
    quad_peak_N: list[float] = field(default_factory=list)
    frame_rms_Nm: list[float] = field(default_factory=list)
    gain_median: list[float] = field(default_factory=list)
    moment_rows: list = field(default_factory=list)
    model: Model | None = None
    results: object = None
    controls: dict = field(default_factory=dict)
    columns: dict = field(default_factory=dict)


def run_with_controls(model: Model, names, **solver_options):
    """Run ``model``; also return the constraint force (n,) of each control load in ``names`` at
    every output frame (N, or N mm for rotations; the solver's Results keep actuator forces only)."""
    from ..solver.run import run_model
    idx = {n: [L.name for L in model.loads].index(n) for n in names}
    rec = {n: [] for n in names}

    def on_frame(comp, t):
        for n, i in idx.items():
            rec[n].append(float(comp.loads.force[i]))

    res = run_model(model, progress=False, on_frame=on_frame, **solver_options)
    return res, {n: np.asarray(v) for n, v in rec.items()}


def quad_length(model: Model, results) -> np.ndarray:
    """Length (n,) [mm] of the quadriceps line (patella point -> femoral point of the 'quadriceps'
    actuator) at every output frame."""
    q = [L for L in model.loads if L.name == "quadriceps"][0]
    bi = {n: i for i, n in enumerate(results.body_names)}
    P = results.body_poses
    a = np.einsum("nij,j->ni", P[:, bi["patella"], :3, :3], q.point) + P[:, bi["patella"], :3, 3]
    b = np.einsum("nij,j->ni", P[:, bi[q.relative_to], :3, :3], q.point_b) + P[:, bi[q.relative_to], :3, 3]
    return np.linalg.norm(a - b, axis=1)


def _seat(model: Model, force: float) -> Model:
    """The quadriceps actuator replaced by a constant tension ``force`` [N] (ramped in the settle
    step like the hip load): a force on the patella towards the femoral end, fixed in the femur
    frame, and its reaction on the femur."""
    m = copy.deepcopy(model)
    q = [L for L in m.loads if L.name == "quadriceps"][0]
    u = np.asarray(q.point_b, float) - np.asarray(q.point, float)
    u /= np.linalg.norm(u)
    hip = [L for L in m.loads if L.name == "hip_vertical"][0]
    amp = m.amplitude(hip.amplitude)
    settle = m.steps[0].duration
    ramp = amp.value[amp.time <= settle]
    ts = amp.time[amp.time <= settle]
    w = ramp / ramp[-1] if ramp[-1] != 0 else np.linspace(0, 1, len(ramp))
    from ..model.model import Amplitude
    m.amplitudes.append(Amplitude("quad_seat", np.concatenate([ts, [m.total_time() + 1.0]]),
                                  np.concatenate([w, [1.0]])))
    m.loads = [L for L in m.loads if L.name != "quadriceps"]
    m.loads += [Load("quad_seat", "force", "patella", vector=u, point=np.asarray(q.point, float), magnitude=force,
                     amplitude="quad_seat", frame="femur"),
                Load("quad_seat_reaction", "force", q.relative_to, vector=-u, point=np.asarray(q.point_b, float),
                     magnitude=force, amplitude="quad_seat", frame="femur")]
    return m


def write_profile(path, columns: dict[str, np.ndarray], excursion_mm: np.ndarray, note: str = "") -> Path:
    """A gait profile CSV (the GaitCase columns present in ``columns`` + quad_excursion_mm)."""
    from ..io_util import atomic_path
    path = Path(path)
    keys = [k for k in PROFILE_COLUMNS + ["hamstrings_N"] if k in columns]
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        fh.write("# kneeprep gait profile with a calibrated quadriceps excursion (kneeprep.experiments.gait)\n")
        if note:
            fh.write(f"# {note}\n")
        w = csv.writer(fh)
        w.writerow(keys + ["quad_excursion_mm"])
        for i in range(len(excursion_mm)):
            w.writerow([f"{columns[k][i]:.6g}" for k in keys] + [f"{excursion_mm[i]:.6f}"])
    return path


def _smooth(x, n):
    if n <= 1:
        return x
    k = np.ones(n) / n
    pad = np.concatenate([np.full(n // 2, x[0]), x, np.full(n - 1 - n // 2, x[-1])])
    return np.convolve(pad, k, mode="valid")


def swing_tone_targets(pct, swing_window, quad_tone: float, tone_taper: float, q_rows) -> np.ndarray:
    """Quadriceps force target per profile row inside ``swing_window`` [N]: ``quad_tone``, or
    with ``tone_taper`` > 0 [gait %] a linear fall from the force ``q_rows`` had at the last row
    before the window (if higher) to ``quad_tone`` over the first ``tone_taper`` % of the window."""
    pct = np.asarray(pct, float)
    tone = np.full(len(pct), float(quad_tone))
    before = np.flatnonzero(pct < swing_window[0])
    if tone_taper > 0 and before.size:
        w = np.clip(1.0 - (pct - swing_window[0]) / tone_taper, 0.0, 1.0)
        tone += max(float(np.asarray(q_rows, float)[before[-1]]) - quad_tone, 0.0) * w
    return tone


def calibrate_excursion(base: Model, case, side: str | None = None, *, iterations: int = 3,
                        seat_force: float = 300.0, gain: float = 6000.0, smooth: int = 3, relax: float = 0.7,
                        solver_options: dict | None = None, workdir=None,
                        initial_excursion=None, swing_window=None, quad_tone: float = 50.0,
                        tone_stiffness: float = 150.0, initial_ankle_torque=None,
                        tone_taper: float = 0.0) -> GaitCalibration:
    """Quadriceps excursion per profile row that makes the quadriceps carry the knee's flexion
    moment along the profile (module docstring).

    Parameters
    ----------
    base : base Model (with patella), condition already applied
    case : GaitCase (its ``flexion_control`` is overridden with ``"prescribed"``; a
        ``quad_excursion_mm`` column of its profile is ignored)
    iterations : excursion-actuator runs after the seating run
    seat_force : quadriceps tension of the seating run [N]
    gain : first estimate of the flexion moment per mm of quadriceps shortening [N mm/mm]
        (about 5500 measured on lenhart2015: the slope of moment change against excursion
        change between calibration runs)
    smooth : moving-average width over output frames of the moment before each update
    relax : under-relaxation of each update
    initial_excursion : (k,) mm per profile row to start from (e.g. another condition's
        calibration); the seating run is then skipped
    swing_window : (start, end) percent, optional: rows inside carry the flexion moment by the
        ankle flexion torque instead (updated ``+= relax M``), the quadriceps being driven to
        ``quad_tone`` [N] (excursion steps (F - tone) / ``tone_stiffness`` [N/mm], at most 2 mm;
        the torque update takes the moment expected after that step, M - gain x step):
        late swing as in vivo, where the shank's inertia (in the rig: the ankle flexion torque of
        the profile) extends the knee against the hamstrings and the quadriceps is nearly silent
    initial_ankle_torque : (k,) N m per row to start the ankle flexion torque from
    tone_taper : gait percent over which the quadriceps target falls linearly from its force at the
        last row before ``swing_window`` to ``quad_tone`` (0: a step to the tone at the window's
        start, which jolts the lightly loaded knee)

    Returns
    -------
    GaitCalibration
    """
    from ..model.loads import DEFAULT_GAIT_PROFILE, _read_table, make_case
    opts = dict(solver_options or {})
    side = side or base.meta.get("side", "right")
    src = Path(case.profile or DEFAULT_GAIT_PROFILE)
    cols = _read_table(src, PROFILE_COLUMNS)
    cols = {k: v for k, v in cols.items() if k != "quad_excursion_mm"}
    pct = cols["percent"]
    tmp = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="kneeprep_gait_"))
    tmp.mkdir(parents=True, exist_ok=True)
    cal = GaitCalibration(percent=pct.copy(), excursion_mm=np.zeros(len(pct)), columns=cols)

    def build(exc):
        p = write_profile(tmp / "profile.csv", cols, exc)
        c = case.model_copy(update={"profile": p, "flexion_control": "prescribed"})
        return make_case(base, c, side)

    def at_rows(res, series):
        t_row = case.settle + pct / 100.0 * case.cycle_time
        return np.interp(t_row, res.time, series)

    def record(m, res, ctrl):
        M = np.nan_to_num(ctrl["knee_flexion"])
        gait = res.time >= case.settle
        Mr = at_rows(res, _smooth(M, smooth))
        cal.residual_Nm.append(float(np.sqrt(np.mean(Mr ** 2)) / 1000.0))
        cal.peak_residual_Nm.append(float(np.abs(Mr).max() / 1000.0))
        cal.frame_rms_Nm.append(float(np.sqrt(np.mean(M[gait] ** 2)) / 1000.0))
        cal.model, cal.results, cal.controls = m, res, ctrl
        return Mr

    win = np.zeros(len(pct), bool)
    if swing_window is not None:
        win = (pct >= swing_window[0]) & (pct <= swing_window[1])
    if initial_ankle_torque is not None:
        cols["ankle_flexion_Nm"] = np.asarray(initial_ankle_torque, float).reshape(-1).copy()
    prev = None
    if initial_excursion is None:
        # 0. seating run: constant quadriceps tension
        m_q = build(np.zeros(len(pct)))
        m0 = _seat(m_q, seat_force)
        res, ctrl = run_with_controls(m0, ["knee_flexion"], **opts)
        if not res.complete:
            raise KneeprepError(f"gait calibration: the seating run stopped early: {res.message}")
        q = [L for L in m_q.loads if L.name == "quadriceps"][0]
        L_ref = float(np.linalg.norm(np.asarray(q.point_b) - np.asarray(q.point)))
        M = record(m0, res, ctrl)
        cal.quad_peak_N.append(float(seat_force))
        exc = (L_ref - at_rows(res, quad_length(m_q, res))) - M / gain
    else:
        exc = np.asarray(initial_excursion, float).reshape(-1).copy()
        if exc.shape != pct.shape:
            raise KneeprepError(f"gait calibration: initial_excursion has {exc.size} values, the profile "
                                f"{src} has {pct.size} rows")
    for k in range(iterations):
        m = build(exc)
        res, ctrl = run_with_controls(m, ["knee_flexion"], **opts)
        if not res.complete:
            raise KneeprepError(f"gait calibration run {k + 1}: stopped early: {res.message}")
        M_new = record(m, res, ctrl)
        q_force = np.nan_to_num(np.asarray(res.actuator_forces)[:, [L.name for L in m.loads].index("quadriceps")])
        cal.quad_peak_N.append(float(q_force.max()))
        G = np.full(len(pct), gain)
        if prev is not None:
            dm, de = np.where(win, 0.0, M_new) - prev[1], np.where(win, 0.0, exc - prev[0])
            if float(de @ de) > 0:
                g = float(np.clip((dm @ de) / (de @ de), gain / 3, 3 * gain))
                with np.errstate(divide="ignore", invalid="ignore"):
                    sec = np.where(np.abs(de) > 0.2, dm / de, g)
                G = _smooth(np.clip(np.nan_to_num(sec, nan=g), g / 3, 3 * g), 5)
        cal.gain_median.append(float(np.median(G)))
        cal.moment_rows.append(M_new.copy())
        prev = (exc.copy(), M_new)
        step = relax * _smooth(M_new, 3) / G
        if win.any():
            # swing window: the ankle flexion torque takes the flexion moment (N mm -> N m), and
            # the quadriceps is driven to its tone along its series stiffness (bounded steps)
            q_rows = at_rows(res, _smooth(q_force, smooth))
            tone = swing_tone_targets(pct, swing_window, quad_tone, tone_taper, q_rows)
            step = np.where(win, np.clip((q_rows - tone) / tone_stiffness, -2.0, 2.0), step)
            # the torque takes the moment expected after this quadriceps step (dM/d exc = gain)
            m_next = _smooth(M_new, 3) - gain * step
            cols["ankle_flexion_Nm"] = cols["ankle_flexion_Nm"] + np.where(win, relax * m_next / 1000.0, 0.0)
            prev = (exc.copy(), np.where(win, 0.0, M_new))
        exc = exc - step
    cal.excursion_mm = exc
    cal.columns = cols
    return cal


@dataclass
class CalibratedGaitCase:
    """An experiment case: the GaitCase ``gait`` with its quadriceps excursion calibrated on each
    model it is built for (:func:`calibrate_excursion`), then run once more with that excursion.

    ``flexion_control``: of the final run; ``"prescribed"`` (default) keeps the flexion held to
    the profile (the constraint then carries only the calibration residual, reported in
    ``meta['gait_residual_Nm']``), ``"quadriceps"`` releases it (open loop on the calibrated
    excursion).  ``quad_tone``: the quadriceps force [N] the calibration drives to inside
    ``swing_window``, with excursion steps (F - tone) / ``tone_stiffness`` [N/mm]."""
    gait: object = None
    iterations: int = 4
    initial_excursion: object = None
    swing_window: object = None
    initial_ankle_torque: object = None
    seat_force: float = 300.0
    quad_tone: float = 50.0
    tone_stiffness: float = 150.0
    tone_taper: float = 0.0
    flexion_control: str = "prescribed"
    solver_options: dict | None = None
    name: str = "gait"
    kind: str = "gait_calibrated"
    last: GaitCalibration | None = None

    def __post_init__(self):
        if self.gait is None:
            from ..model.params import GaitCase
            self.gait = GaitCase(name=self.name, ankle_ml_control="displacement")

    def build(self, model: Model, side: str) -> Model:
        from ..model.loads import make_case
        tmp = Path(tempfile.mkdtemp(prefix="kneeprep_gait_"))
        cal = calibrate_excursion(model, self.gait, side, iterations=self.iterations, seat_force=self.seat_force,
                                  solver_options=self.solver_options, workdir=tmp,
                                  initial_excursion=self.initial_excursion, swing_window=self.swing_window,
                                  initial_ankle_torque=self.initial_ankle_torque, quad_tone=self.quad_tone,
                                  tone_taper=self.tone_taper,
                                  tone_stiffness=self.tone_stiffness)
        self.last = cal
        p = write_profile(tmp / "calibrated_profile.csv", cal.columns, cal.excursion_mm,
                          note=f"residual flexion moment per run [N m]: {np.round(cal.residual_Nm, 3).tolist()}")
        c = self.gait.model_copy(update={"profile": p, "flexion_control": self.flexion_control, "name": self.name})
        m = make_case(model, c, side)
        m.meta["gait_residual_Nm"] = repr([round(x, 4) for x in cal.residual_Nm])
        m.meta["gait_calibrated_profile"] = p.read_text()
        return m

    def percent(self, time_s) -> np.ndarray:
        """Gait-cycle percent of output times (negative in the settle step)."""
        return (np.asarray(time_s, float) - self.gait.settle) / self.gait.cycle_time * 100.0

    @property
    def start_percent(self) -> float:
        return 0.0
