"""The build report: one HTML page with PNG figures and CSV tables.

Inputs (all optional except at least one case):
  OUT/<condition>/<case>/kinematics.csv, forces.csv, post_summary.json
  OUT/mesh/mesh_quality.json, OUT/surfaces/surface_report.json, OUT/manifest.json
Outputs in ``out_dir``: index.html, fig_*.png, summary.csv,
laxity_envelopes.csv, literature.csv, a copy of each case's kinematics and
forces CSV, report.json.  Every number shown in an HTML table is the same
string as in the corresponding CSV (the CSV is written first, the HTML
shows its cells).
"""
from __future__ import annotations

import csv
import html
import io
import json
import platform
import re
import shutil
from pathlib import Path

import numpy as np

from kneeprep.errors import KneeprepError
from kneeprep.io_util import atomic_path, file_hash, write_json_atomic, write_text_atomic
from kneeprep.post import laxity as _lax
from kneeprep.post.tables import read_csv

STAGE_DIRS = {"images", "segment", "surfaces", "mesh", "assemble", "report", "loop", "decks", "solve", "post"}
TF_LABELS = [("tf_flexion_deg", "Flexion (deg)"), ("tf_valgus_deg", "Valgus (+) / varus (-) (deg)"),
             ("tf_external_deg", "External (+) / internal (-) (deg)"), ("tf_lateral_mm", "Lateral (+) (mm)"),
             ("tf_anterior_mm", "Anterior (+) (mm)"), ("tf_superior_mm", "Superior (+) (mm)")]
PF_LABELS = [("pf_flexion_deg", "PF flexion (deg)"), ("pf_lateral_spin_deg", "Lateral spin (deg)"),
             ("pf_lateral_tilt_deg", "Lateral tilt (deg)"), ("pf_lateral_mm", "Lateral shift (mm)"),
             ("pf_anterior_mm", "Anterior (mm)"), ("pf_superior_mm", "Superior (mm)")]
SUMMARY_COLUMNS = ("condition", "case", "frames", "flexion_min_deg", "flexion_max_deg", "anterior_min_mm",
                   "anterior_max_mm", "valgus_min_deg", "valgus_max_deg", "external_min_deg", "external_max_deg",
                   "quadriceps_max_N", "tf_contact_max_N", "pf_contact_max_N", "lig_total_max_N",
                   "separation_max_mm", "subluxed")
#: separation_max_mm: largest change of tf_superior_mm from the case's first frame (the reference
#: pose) [mm], kneeprep.post.laxity.joint_separation; subluxed: above its MAX_SEPARATION_MM
_PALETTE = ["#c0392b", "#e67e22", "#2e8b57", "#8e44ad", "#17a2b8", "#7f6000", "#d63384", "#555555"]
_INTACT = "#1f3b73"


# ------------------------------------------------------------ inputs ----
def _natural_key(s: str):
    """Sort key treating embedded numbers (also decimals: pcl_0.15 < pcl_0.2) as numbers."""
    return [(1, float(t), "") if i % 2 else (0, 0.0, t) for i, t in enumerate(re.split(r"(\d+(?:\.\d+)?)", s))]


def collect_build(build_dir) -> dict:
    """Gather the report inputs of a build directory.

    Returns
    -------
    dict with "cases" {(condition, case): {"kinematics": table, "forces": table
    or None, "summary": dict or None, "dir": Path}}, "mesh_quality",
    "surface_report", "manifest" (dicts or None) and "build_dir".
    """
    root = Path(build_dir)
    if not root.is_dir():
        raise KneeprepError(f"{root}: build directory not found")
    cases = {}
    for kin in sorted(root.glob("*/*/kinematics.csv")):
        cond, case = kin.parent.parent.name, kin.parent.name
        if cond in STAGE_DIRS or cond.startswith("."):
            continue
        f = kin.parent / "forces.csv"
        s = kin.parent / "post_summary.json"
        cases[(cond, case)] = {"kinematics": read_csv(kin, allow_nan=True),
                               "forces": read_csv(f, required=("time_s",), allow_nan=True) if f.exists() else None,
                               "summary": _read_json(s), "dir": kin.parent,
                               "files": [p for p in (kin, f) if p.exists()]}
    return {"cases": cases, "mesh_quality": _read_json(root / "mesh" / "mesh_quality.json"),
            "surface_report": _read_json(root / "surfaces" / "surface_report.json"),
            "manifest": _read_json(root / "manifest.json"), "build_dir": root}


def _read_json(p: Path):
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise KneeprepError(f"{p}: not valid JSON ({e})") from None


# ------------------------------------------------------------ helpers ---
def _cond_key(c: str):
    return (0 if "intact" in c.lower() else 1, _natural_key(c))


def _source_label(source: str) -> str:
    """'Markolf KL, Graff-Radford A, ... 1978;60' -> 'Markolf 1978'."""
    first = re.split(r"[\s,.]+", source.strip())[0] if source.strip() else "?"
    year = re.search(r"\b(19|20)\d\d\b", source)
    return f"{first} {year.group(0)}" if year else first


def condition_colours(conditions) -> dict[str, str]:
    """Fixed colours: intact dark blue, then a palette (or a sequential map for long sweeps)."""
    conds = sorted(set(conditions), key=_cond_key)
    import matplotlib
    others = [c for c in conds if "intact" not in c.lower()]
    out = {c: _INTACT for c in conds if "intact" in c.lower()}
    # a sweep (>= 3 conditions that differ only by a number, e.g. pcl_residual_0.15 ... 0.9) gets a
    # sequential colour map, ordered by its value; the remaining conditions take the palette
    groups: dict[str, list[str]] = {}
    for c in others:
        groups.setdefault(re.sub(r"\d+(?:\.\d+)?", "#", c), []).append(c)
    maps = iter(["plasma", "viridis", "cividis"])
    rest = []
    for members in groups.values():
        if len(members) >= 3 and any(ch.isdigit() for ch in members[0]):
            cmap = matplotlib.colormaps[next(maps, "plasma")]
            for i, c in enumerate(members):
                out[c] = matplotlib.colors.to_hex(cmap(0.05 + 0.8 * i / (len(members) - 1)))
        else:
            rest += members
    out.update({c: _PALETTE[i % len(_PALETTE)] for i, c in enumerate(rest)})
    return {c: out[c] for c in conds}


def case_kind(case: str, entry: dict | None = None) -> str:
    """The load-case kind: post_summary.json's case_kind (from the deck's meta), else guessed from the name."""
    k = ((entry or {}).get("summary") or {}).get("case_kind")
    if k:
        return str(k)
    low = case.lower()
    for key, kind in (("lax", "laxity"), ("gait", "gait"), ("passive", "passive_flexion"), ("mri", "dynamic_mri")):
        if key in low:
            return kind
    return "other"


def _xaxis(case: str, kin: dict, kind: str | None = None) -> tuple[np.ndarray, str]:
    kind = kind or case_kind(case)
    t = np.asarray(kin["time_s"], float)
    fl = np.asarray(kin.get("tf_flexion_deg", np.full_like(t, np.nan)), float)
    if kind == "gait" and len(t) > 1 and t[-1] > t[0]:
        return 100.0 * (t - t[0]) / (t[-1] - t[0]), "Gait cycle (%)"
    if np.isfinite(fl).any() and np.nanmax(fl) - np.nanmin(fl) >= 10.0 and not _is_laxity(kind):
        # the settle transient (frames before the flexion sweep starts) would draw vertical spikes at the
        # start flexion: hide it (x = NaN) in plots against flexion; the CSV tables keep every frame
        x = fl.copy()
        moved = np.flatnonzero(np.abs(fl - fl[0]) > 0.5)
        if len(moved) and moved[0] > 1:
            x[:moved[0] - 1] = np.nan
        return x, "Tibiofemoral flexion (deg)"
    return t, "Time (s)"


def _is_laxity(kind: str) -> bool:
    return kind in ("laxity", "anterior_laxity_peer")


def _num(v) -> str:
    """The one number format of the report (CSV cell == HTML cell): integers as they are, reals with 2 decimals."""
    if isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)):
        return str(int(v))
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not np.isfinite(f):
        return ""
    return "0.00" if abs(f) < 0.005 else f"{f:.2f}"


def _rng(a):
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return (float(a.min()), float(a.max())) if len(a) else (np.nan, np.nan)


def _write_rows_csv(path: Path, header, rows) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def _html_table(header, rows, cls="data", table_id=None) -> str:
    idattr = f' id="{html.escape(table_id)}"' if table_id else ""
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return (f'<div class="scroll"><table class="{cls}"{idattr}><thead><tr>{h}</tr></thead>'
            f"<tbody>{body}</tbody></table></div>")


def _savefig(fig, path: Path, dpi: int) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)


def _style():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    plt.rcParams.update({"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
                         "axes.spines.top": False, "axes.spines.right": False, "axes.grid": True,
                         "grid.alpha": 0.3, "lines.linewidth": 1.6, "savefig.facecolor": "white"})
    return plt


# ------------------------------------------------------------ figures ---
def _fig_kinematics(plt, case, entries, colours, labels, path, dpi, measured=None) -> bool:
    if not any(all(k in e["kinematics"] for k, _ in labels) for e in entries.values()):
        return False
    fig, axs = plt.subplots(2, 3, figsize=(10, 5.6), constrained_layout=True)
    xlabel = None
    for cond, e in entries.items():
        kin = e["kinematics"]
        if not all(k in kin for k, _ in labels):
            continue
        x, xlabel = _xaxis(case, kin, case_kind(case, e))
        for ax, (k, lab) in zip(axs.flat, labels):
            ax.plot(x, kin[k], color=colours[cond], label=cond)
    for label, tab in (measured or {}).items():
        x, _ = _xaxis(case, tab)
        for ax, (k, lab) in zip(axs.flat, labels):
            if k in tab:
                ax.plot(x, tab[k], color="0.35", ls="--", lw=1.3, label=f"{label} (measured)")
    for ax, (k, lab) in zip(axs.flat, labels):
        ax.set_ylabel(lab)
        ax.set_xlabel(xlabel)
    axs.flat[0].legend(loc="best", frameon=False)
    fig.suptitle(f"{'Tibiofemoral' if labels is TF_LABELS else 'Patellofemoral'} kinematics: {case}")
    _savefig(fig, path, dpi)
    return True


def _fig_ligaments(plt, case, entries, path, dpi) -> bool:
    conds = [c for c, e in entries.items() if e["forces"] is not None and _lig_cols(e["forces"])]
    if not conds:
        return False
    every = sorted({c for cond in conds for c in _lig_cols(entries[cond]["forces"])}, key=_natural_key)
    peak = {c: max(float(np.nanmax(np.r_[0.0, entries[cond]["forces"].get(c, np.zeros(1))])) for cond in conds)
            for c in every}
    allcols = [c for c in every if peak[c] >= 0.5]            # structures never above 0.5 N are listed, not drawn
    idle = [c[:-2] for c in every if c not in allcols]
    cmap = plt.get_cmap("tab10")
    styles = ["-", "--", ":", "-."]
    col = {c: (cmap(i % 10), styles[(i // 10) % 4]) for i, c in enumerate(allcols)}
    fig, axs = plt.subplots(1, len(conds), figsize=(4.2 * len(conds) + 1.5, 3.6), squeeze=False, sharey=True,
                            constrained_layout=True)
    for ax, cond in zip(axs[0], conds):
        f = entries[cond]["forces"]
        x, xlabel = _xaxis(case, entries[cond]["kinematics"], case_kind(case, entries[cond]))
        for c in _lig_cols(f):
            if c in col:
                ax.plot(x, f[c], color=col[c][0], ls=col[c][1], label=c[:-2])
        ax.set_title(cond)
        ax.set_xlabel(xlabel)
    axs[0][0].set_ylabel("Ligament force (N)")
    handles = [plt.Line2D([], [], color=col[c][0], ls=col[c][1], label=c[:-2]) for c in allcols]
    fig.legend(handles=handles, loc="outside right center", frameon=False)
    fig.suptitle(f"Ligament recruitment: {case}" + (f"\n(below 0.5 N throughout: {', '.join(idle)})" if idle else ""))
    _savefig(fig, path, dpi)
    return True


def _lig_cols(f: dict) -> list[str]:
    skip = {"quadriceps_N"}
    return [c for c in f if c.endswith("_N") and c not in skip and not c.startswith(("lig_", "tf_", "pf_", "applied_"))]


def _fig_contact(plt, case, entries, colours, path, dpi) -> bool:
    conds = [c for c, e in entries.items() if e["forces"] is not None and "tf_medial_contact_N" in e["forces"]]
    if not conds:
        return False
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    outline = None
    for cond in conds:
        f, kin = entries[cond]["forces"], entries[cond]["kinematics"]
        x, xlabel = _xaxis(case, kin, case_kind(case, entries[cond]))
        a1.plot(x, f["tf_medial_contact_N"], color=colours[cond], label=f"{cond} medial")
        a1.plot(x, f["tf_lateral_contact_N"], color=colours[cond], ls="--", label=f"{cond} lateral")
        if "pf_contact_N" in f:
            a1.plot(x, f["pf_contact_N"], color=colours[cond], ls=":", label=f"{cond} PF")
        for k, ls in (("medial", "-"), ("lateral", "--")):
            cx, cy = f.get(f"tf_{k}_cop_lateral_mm"), f.get(f"tf_{k}_cop_anterior_mm")
            if cx is not None and cy is not None and np.isfinite(cx).any():
                a2.plot(cx, cy, color=colours[cond], ls=ls, lw=1.4)
                i = np.flatnonzero(np.isfinite(cx))
                a2.plot(cx[i[0]], cy[i[0]], "o", color=colours[cond], ms=4)
                a2.plot(cx[i[-1]], cy[i[-1]], "s", color=colours[cond], ms=4)
        s = entries[cond].get("summary") or {}
        outline = outline or s.get("plateau_outline")
    a1.set_xlabel(xlabel)
    a1.set_ylabel("Contact force (N)")
    a1.legend(frameon=False, fontsize=7)
    a1.set_title("Contact force")
    if outline:
        for name, poly in outline.items():
            p = np.asarray(poly, float)
            if p.ndim == 2 and len(p) > 2:
                p = np.vstack([p, p[:1]])
                a2.fill(p[:, 0], p[:, 1], color="0.9", zorder=0)
                a2.plot(p[:, 0], p[:, 1], color="0.5", lw=0.8, zorder=0)
    a2.axhline(0, color="0.7", lw=0.6)
    a2.axvline(0, color="0.7", lw=0.6)
    a2.set_aspect("equal", adjustable="datalim")
    a2.set_xlabel("Medial (-) / lateral (+) (mm, tibial frame)")
    a2.set_ylabel("Posterior (-) / anterior (+) (mm)")
    a2.set_title("Centre of pressure on the tibial plateau\n(solid medial, dashed lateral; o start, s end)")
    handles = [plt.Line2D([], [], color=colours[c], label=c) for c in conds]
    a2.legend(handles=handles, frameon=False, loc="upper right", fontsize=7)
    fig.suptitle(f"Tibiofemoral contact: {case}")
    _savefig(fig, path, dpi)
    return True


def _fig_quadriceps(plt, case, entries, colours, path, dpi) -> bool:
    conds = [c for c, e in entries.items() if "quadriceps_N" in e["kinematics"]]
    if not conds:
        return False
    fig, ax = plt.subplots(figsize=(5, 3.4), constrained_layout=True)
    for cond in conds:
        x, xlabel = _xaxis(case, entries[cond]["kinematics"], case_kind(case, entries[cond]))
        ax.plot(x, entries[cond]["kinematics"]["quadriceps_N"], color=colours[cond], label=cond)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("Quadriceps force (N)")
    ax.legend(frameon=False)
    ax.set_title(f"Quadriceps force: {case}")
    _savefig(fig, path, dpi)
    return True


def _fig_laxity(plt, envelopes, colours, literature, path, dpi) -> bool:
    dofs = [d for d in ("ap", "vv", "ie") if any(d in e for e in envelopes.values())]
    if not dofs:
        return False
    fig, axs = plt.subplots(2, len(dofs), figsize=(4.6 * len(dofs) + 0.8, 7.0), squeeze=False,
                            constrained_layout=True)
    names = {"ap": ("Anterior (+) / posterior (-) from unloaded (mm)", "Total AP laxity (mm)"),
             "vv": ("Valgus (+) / varus (-) from unloaded (deg)", "Total VV laxity (deg)"),
             "ie": ("External (+) / internal (-) from unloaded (deg)", "Total IE laxity (deg)")}
    markers = ["D", "^", "v", "P", "X", "*"]
    src_marker: dict[str, str] = {}
    for j, d in enumerate(dofs):
        top, bot = axs[0][j], axs[1][j]
        for cond, env in envelopes.items():
            if d not in env:
                continue
            e = env[d]
            ref = np.where(np.isfinite(e["disp_zero"]), e["disp_zero"], 0.0)
            top.plot(e["flexion_deg"], e["disp_pos"] - ref, color=colours[cond], marker="o", ms=3, label=cond)
            top.plot(e["flexion_deg"], e["disp_neg"] - ref, color=colours[cond], marker="o", ms=3)
            bot.plot(e["flexion_deg"], e["total"], color=colours[cond], marker="o", ms=3, label=cond)
            peak = np.nanmax(np.abs(np.r_[e["load_pos"], e["load_neg"]]))
            top.set_title(f"{d.upper()} envelope (loads +-{peak:.0f} {_lax.DOFS[d][2]})")
        for r in literature:
            if r["dof"] != d or r["kind"] not in ("total", "anterior", "internal", "external"):
                continue
            src = _source_label(r["source"])
            mk = src_marker.setdefault(src, markers[len(src_marker) % len(markers)])
            ax = bot if r["kind"] == "total" else top
            y = -r["value"] if r["kind"] == "internal" else r["value"]
            ax.plot(r["flexion_deg"], y, mk, color="0.3", mfc="none", ms=7, mew=1.2)
        lo = min(a.get_xlim()[0] for a in (top, bot))
        hi = max(a.get_xlim()[1] for a in (top, bot))
        top.set_xlim(lo, hi)
        bot.set_xlim(lo, hi)
        top.set_ylabel(names[d][0])
        bot.set_ylabel(names[d][1])
        bot.set_xlabel("Tibiofemoral flexion (deg)")
        top.set_xlabel("Tibiofemoral flexion (deg)")
    handles = [plt.Line2D([], [], color=colours[c], marker="o", label=c) for c in envelopes]
    handles += [plt.Line2D([], [], ls="", marker=m, color="0.3", mfc="none", label=f"{s} (population mean)")
                for s, m in src_marker.items()]
    fig.legend(handles=handles, loc="outside lower center", ncol=min(4, len(handles)), frameon=False, fontsize=8)
    fig.suptitle("Laxity envelopes (open markers: literature population means, other loads and devices; "
                 "plausibility only)")
    _savefig(fig, path, dpi)
    return True


# ------------------------------------------------------------ tables ----
def _summary_rows(cases) -> list[list[str]]:
    rows = []
    for (cond, case), e in sorted(cases.items(), key=lambda kv: (_natural_key(kv[0][1]), _cond_key(kv[0][0]))):
        k, f = e["kinematics"], e["forces"] or {}
        get = lambda t, c: t.get(c, np.array([np.nan]))  # noqa: E731
        fl, ap = _rng(get(k, "tf_flexion_deg")), _rng(get(k, "tf_anterior_mm"))
        vv, ie = _rng(get(k, "tf_valgus_deg")), _rng(get(k, "tf_external_deg"))
        tf = np.asarray(f.get("tf_contact_N", np.array([np.nan])))
        sep = _lax.joint_separation({"tf_superior_mm": get(k, "tf_superior_mm")})
        rows.append([cond, case, str(len(k["time_s"])), _num(fl[0]), _num(fl[1]), _num(ap[0]), _num(ap[1]),
                     _num(vv[0]), _num(vv[1]), _num(ie[0]), _num(ie[1]),
                     _num(_rng(get(k, "quadriceps_N"))[1]), _num(_rng(tf)[1]),
                     _num(_rng(get(k, "pf_contact_N"))[1]), _num(_rng(f.get("lig_total_N", [np.nan]))[1]),
                     _num(sep), "" if not np.isfinite(sep) else ("yes" if sep > _lax.MAX_SEPARATION_MM else "no")])
    return rows


def _flat(d, prefix="", depth=0) -> dict:
    out = {}
    for k, v in (d or {}).items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and depth < 3:
            out.update(_flat(v, key + ".", depth + 1))
        elif isinstance(v, (int, float, bool, str)) or v is None:
            out[key] = v
    return out


def _structures_table(doc, max_cols=12):
    """Rows per structure from a stage JSON report ({"structures": {name: {...}}} or {name: {...}})."""
    if not isinstance(doc, dict):
        return None
    structs = doc.get("structures") if isinstance(doc.get("structures"), dict) else \
        {k: v for k, v in doc.items() if isinstance(v, dict)}
    if not structs:
        return None
    flats = {n: _flat(v) for n, v in structs.items() if isinstance(v, dict)}
    cols = []
    for fl in flats.values():
        for c in fl:
            if c not in cols and all(c in g for g in flats.values()) and not c.endswith(("params", "label")):
                cols.append(c)
    # top-level figures first, then minima/medians of nested statistics (the quality-relevant ones)
    rank = lambda c: (0 if "." not in c else 1 if c.endswith((".min", ".median")) else 2)  # noqa: E731
    cols = sorted(cols, key=lambda c: (rank(c), cols.index(c)))[:max_cols]
    rows = [[n] + [_num(fl[c]) if not isinstance(fl[c], (bool, str)) else str(fl[c]) for c in cols]
            for n, fl in flats.items()]
    return ["structure"] + cols, rows


MESH_TABLE_HEADER = ["structure", "elements", "inverted", "sj_min", "sj_p1", "ar_max",
                     "distance_mean_mm", "distance_max_mm", "volume_error_pct", "targets_not_met",
                     "target_repaired"]


def _mesh_quality_table(doc):
    """Rows per structure of the mesh stage's mesh_quality.json (``structures.<name>`` with
    ``quality``, ``distance_mm``, ``volume_error`` and ``checks``): the figures the issue-3
    targets are judged on, the targets not met, and whether the target surface was repaired
    (tunnels plugged: its figures are then against the repaired surface, ``+x % plugged`` the
    volume the plugs added).  None when the document is not in that format."""
    structs = (doc or {}).get("structures") if isinstance(doc, dict) else None
    if not isinstance(structs, dict) or not structs or not all(
            isinstance(v, dict) and isinstance(v.get("quality"), dict) and "checks" in v
            for v in structs.values()):
        return None

    def f3(v):
        try:
            return f"{float(v):.3f}"
        except (TypeError, ValueError):
            return ""
    rows = []
    for name, st in structs.items():
        q = st["quality"]
        d = ((st.get("distance_mm") or {}).get("mesh_to_target") or {})
        ve = st.get("volume_error")
        miss = [k for k, ok in (st.get("checks") or {}).items() if not ok]
        tr = st.get("target_repair")
        rep = (f"+{100.0 * float(tr['volume_added_fraction']):.1f} % plugged"
               if isinstance(tr, dict) and tr.get("volume_added_fraction") else "no")
        rows.append([name, str(q.get("n_elements", "")), str(q.get("n_inverted", "")),
                     f3(q.get("scaled_jacobian_min")), f3(q.get("scaled_jacobian_p1")),
                     f"{float(q['aspect_ratio_max']):.1f}" if q.get("aspect_ratio_max") is not None
                     else "", f3(d.get("mean")), f3(d.get("max")),
                     f"{100.0 * float(ve):+.2f}" if ve is not None else "",
                     " ".join(miss) if miss else "-", rep])
    return MESH_TABLE_HEADER, rows


def _provenance_rows(manifest, files) -> list[list[str]]:
    import matplotlib
    from kneeprep import __version__
    rows = [["kneeprep", __version__], ["python", platform.python_version()], ["numpy", np.__version__],
            ["matplotlib", matplotlib.__version__]]
    if manifest:
        sp = manifest.get("specimen", {})
        for k in ("id", "side", "file", "file_hash"):
            if k in sp:
                rows.append([f"specimen {k}", str(sp[k])])
        for name, rec in (manifest.get("stages") or {}).items():
            rows.append([f"stage {name}", f"{rec.get('status', '?')}, {rec.get('seconds', '?')} s, started "
                         f"{rec.get('started', '?')}, params {str(rec.get('params_hash', ''))[:12]}"])
            for p, h in (rec.get("inputs") or {}).items():
                rows.append([f"  input of {name}", f"{p} sha256 {str(h)[:16]}"])
    for p in files:
        rows.append(["table", f"{p} sha256 {file_hash(p)[:16]}"])
    return rows


# ------------------------------------------------------------ main ------
def write_report(source, out_dir, *, measured: dict | None = None, title: str | None = None, dpi: int = 150,
                 laxity_bin_deg: float = 5.0, literature=None) -> dict:
    """Write the HTML report with figures and CSV tables.

    Parameters
    ----------
    source : a build directory (see :func:`collect_build`) or the dict that
        function returns (explicit inputs: "cases" is required)
    out_dir : output directory (created); files are written atomically
    measured : optional {label: kinematics CSV path or table}; a label equal
        to a case name is overlaid on that case's kinematics figure, other
        labels get their own figure
    title : page title
    dpi : PNG resolution
    laxity_bin_deg : flexion bin of the laxity envelopes
    literature : literature CSV path (default: the bundled table)

    Returns
    -------
    dict: index (path), figures (names), tables (names), cases.
    """
    plt = _style()
    inp = collect_build(source) if isinstance(source, (str, Path)) else dict(source)
    cases = inp.get("cases") or {}
    if not cases and not measured:
        raise KneeprepError(f"{source}: no case results (no <condition>/<case>/kinematics.csv) to report")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    colours = condition_colours([c for c, _ in cases] or ["intact"])
    by_case: dict[str, dict] = {}
    for (cond, case), e in sorted(cases.items(), key=lambda kv: (_natural_key(kv[0][1]), _cond_key(kv[0][0]))):
        by_case.setdefault(case, {})[cond] = e
    meas = {}
    for label, m in (measured or {}).items():
        meas[label] = read_csv(m, allow_nan=True) if isinstance(m, (str, Path)) else m
    figures, sections, tables = [], [], []

    def fig_html(name, caption):
        return (f'<figure><img src="{name}" alt="{html.escape(caption)}">'
                f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    # summary table
    srows = _summary_rows(cases)
    _write_rows_csv(out / "summary.csv", SUMMARY_COLUMNS, srows)
    tables.append("summary.csv")
    sections.append("<h2>Summary</h2><p>Ranges over each case's output frames (Grood-Suntay, tibia relative to "
                    "femur; <a href=\"summary.csv\">summary.csv</a>). separation_max_mm: the largest change of the "
                    "tibia's superior coordinate from the case's first frame; subluxed: more than "
                    f"{_lax.MAX_SEPARATION_MM:g} mm, the joint came apart (its figures are not a laxity).</p>"
                    + _html_table(SUMMARY_COLUMNS, srows, table_id="summary"))
    # per-case figures
    for case, entries in by_case.items():
        parts = []
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", case)
        ov = {lab: t for lab, t in meas.items() if lab == case}
        for kind, labels in (("tf", TF_LABELS), ("pf", PF_LABELS)):
            name = f"fig_{safe}_{kind}_kinematics.png"
            if _fig_kinematics(plt, case, entries, colours, labels, out / name, dpi, ov if kind == "tf" else None):
                figures.append(name)
                parts.append(fig_html(name, f"{kind.upper()} kinematics, {case} (in plots against flexion the settle "
                                        "frames before the sweep are not drawn; the CSV has every frame)"))
        name = f"fig_{safe}_ligaments.png"
        if _fig_ligaments(plt, case, entries, out / name, dpi):
            figures.append(name)
            parts.append(fig_html(name, f"Ligament forces, {case}"))
        name = f"fig_{safe}_contact.png"
        if _fig_contact(plt, case, entries, colours, out / name, dpi):
            figures.append(name)
            parts.append(fig_html(name, f"Contact force and centre of pressure, {case}"))
        name = f"fig_{safe}_quadriceps.png"
        if _fig_quadriceps(plt, case, entries, colours, out / name, dpi):
            figures.append(name)
            parts.append(fig_html(name, f"Quadriceps force, {case}"))
        links = []
        for cond, e in entries.items():
            for p in e.get("files", []):
                dst = f"{re.sub(r'[^A-Za-z0-9_.-]+', '_', cond)}__{safe}__{Path(p).name}"
                shutil.copyfile(p, out / dst)
                tables.append(dst)
                links.append(f'<a href="{dst}">{html.escape(cond)}: {Path(p).name}</a>')
            if (e.get("summary") or {}).get("complete") is False:
                parts.insert(0, f'<p class="warn">{html.escape(cond)}: the solver run stopped early: '
                                f'{html.escape(str(e["summary"].get("message", "")))}</p>')
        sections.append(f"<h2>Case: {html.escape(case)}</h2>" + "".join(parts)
                        + (f"<p>Tables: {' &middot; '.join(links)}</p>" if links else ""))
    for label, tab in meas.items():
        if label in by_case:
            continue
        name = f"fig_measured_{re.sub(r'[^A-Za-z0-9_.-]+', '_', label)}.png"
        if _fig_kinematics(plt, label, {label: {"kinematics": tab}}, {label: "0.25"}, TF_LABELS, out / name, dpi):
            figures.append(name)
            sections.append(f"<h2>Measured: {html.escape(label)}</h2>" + fig_html(name, f"Measured kinematics, {label}"))
    # laxity envelopes
    lit = _lax.read_literature(literature)
    envelopes: dict[str, dict] = {}
    by_cond: dict[str, list] = {}
    for (cond, case), e in cases.items():
        if _is_laxity(case_kind(case, e)):
            by_cond.setdefault(cond, []).append(e["kinematics"])
    erows = []
    for cond in sorted(by_cond, key=lambda c: (0 if "intact" in c.lower() else 1, _natural_key(c))):
        for d in _lax.DOFS:
            lc = _lax.DOFS[d][0]
            tabs = [t for t in by_cond[cond] if lc in t and np.nanmax(np.abs(t[lc])) > 0]
            if not tabs:
                continue
            env = _lax.laxity_envelope(_lax.merge_tables(tabs), d, bin_deg=laxity_bin_deg)
            if env is None:
                continue
            envelopes.setdefault(cond, {})[d] = env
            for i in range(len(env["flexion_deg"])):
                erows.append([cond, d] + [_num(env[c][i]) for c in _lax.ENVELOPE_COLUMNS])
    lit_rows = [[r["source"], r["test"], _num(r["flexion_deg"]), r["load"], r["quantity"], _num(r["value"]), r["unit"],
                 r["kind"]] for r in lit]
    lit_hdr = ["source", "test", "flexion_deg", "load", "quantity", "value", "unit", "kind"]
    _write_rows_csv(out / "literature.csv", lit_hdr, lit_rows)
    tables.append("literature.csv")
    if envelopes:
        hdr = ["condition", "dof"] + list(_lax.ENVELOPE_COLUMNS)
        _write_rows_csv(out / "laxity_envelopes.csv", hdr, erows)
        tables.append("laxity_envelopes.csv")
        parts = ""
        if _fig_laxity(plt, envelopes, colours, lit, out / "fig_laxity.png", dpi):
            figures.append("fig_laxity.png")
            parts = fig_html("fig_laxity.png", "Laxity envelopes with literature reference values (top: displacement "
                             "from the unloaded position before loading, which is disp_zero in the table below)")
        sections.append("<h2>Laxity envelopes</h2>" + parts +
                        "<p>Displacements at the positive and negative load peaks and at zero load, per flexion bin "
                        "(AP in mm, VV and IE in deg; <a href=\"laxity_envelopes.csv\">laxity_envelopes.csv</a>).</p>"
                        + _html_table(hdr, erows, table_id="laxity"))
    sections.append("<h2>Literature reference values</h2><p>Population means from abstracts; different loads and "
                    "devices: plausibility only (<a href=\"literature.csv\">literature.csv</a>; sources in "
                    "kneeprep/data/literature/SOURCE.md).</p>" + _html_table(lit_hdr, lit_rows, table_id="literature"))
    # earlier stages
    mesh_note = (" Targets (issue 3, the specimen's mesh section): min scaled Jacobian, its 1st "
                 "percentile, max aspect ratio, mean / max boundary distance in mm, volume error "
                 "in %; a repaired target (tunnels plugged) is what the figures are measured "
                 "against, the mesh report's target_repair has them against the original "
                 "surface.")
    for key, heading, fname, table, note in (
            ("mesh_quality", "Mesh quality", "mesh_quality.csv", _mesh_quality_table, mesh_note),
            ("surface_report", "Surfaces", "surfaces.csv", None, "")):
        t = table(inp.get(key)) if table else None
        if not t:  # any other document: its scalar fields
            t, note = _structures_table(inp.get(key)), ""
        if t:
            _write_rows_csv(out / fname, t[0], t[1])
            tables.append(fname)
            sections.append(f"<h2>{heading}</h2><p>From the {key}.json of the build "
                            f"(<a href=\"{fname}\">{fname}</a>).{html.escape(note)}</p>"
                            + _html_table(t[0], t[1], table_id=key))
    files = [p for e in cases.values() for p in e.get("files", [])]
    prow = _provenance_rows(inp.get("manifest"), files)
    _write_rows_csv(out / "provenance.csv", ["item", "value"], prow)
    tables.append("provenance.csv")
    sections.append("<h2>Provenance</h2>" + _html_table(["item", "value"], prow, cls="prov", table_id="provenance"))
    spec = dict((inp.get("manifest") or {}).get("specimen", {}))
    if "side" not in spec:
        sides = {(e.get("summary") or {}).get("side") for e in cases.values()} - {None}
        if len(sides) == 1:
            spec["side"] = sides.pop()
    title = title or f"kneeprep report: {spec.get('id', Path(str(inp.get('build_dir', out))).name)}"
    legend = " ".join(f'<span class="sw" style="background:{c}"></span>{html.escape(k)}' for k, c in colours.items())
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: Helvetica, Arial, sans-serif; max-width: 1150px; margin: 2em auto; color: #222; }}
h1 {{ font-size: 1.5em; }} h2 {{ font-size: 1.2em; border-bottom: 1px solid #ccc; margin-top: 2em; }}
table {{ border-collapse: collapse; font-size: 0.8em; margin: 0.5em 0; }}
td, th {{ border: 1px solid #ccc; padding: 2px 6px; text-align: right; }}
th {{ background: #f2f2f2; }} table.prov td {{ text-align: left; font-family: monospace; }}
figure {{ margin: 1em 0; }} img {{ max-width: 100%; }} figcaption {{ font-size: 0.85em; color: #555; }}
.scroll {{ overflow-x: auto; }} .sw {{ display: inline-block; width: 1.2em; height: 0.7em; margin: 0 0.3em 0 1em; }} .warn {{ color: #b00; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
<p>Side: {html.escape(str(spec.get('side', 'see tables')))}. Conditions: {legend}.
Kinematics: Grood-Suntay, tibia (patella) relative to femur, angles in deg, translations in mm, positive in the
named anatomical direction for both sides (docs/kinematics.md).</p>
{''.join(sections)}
</body></html>
"""
    write_text_atomic(out / "index.html", page)
    rep = {"index": str(out / "index.html"), "figures": figures, "tables": tables,
           "cases": [f"{c}/{k}" for c, k in cases]}
    write_json_atomic(out / "report.json", rep)
    return rep
