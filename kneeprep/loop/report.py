"""Before/after report of the loop: an HTML page with the RMS [max, min] table
per trial and DOF (fitted and held-out marked), the candidate ranking and plots
of model vs measured before and after."""
from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from ..io_util import atomic_path, write_text_atomic
from .residuals import align, dof_unit


def _fmt(s: dict) -> str:
    return f"{s['rms']:.2f} [{s['max']:.2f}, {s['min']:.2f}]"


def _plot(out_dir: Path, name: str, trial, base: dict, final: dict) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    x, b_on, m_on = align(base, trial.measured(), by=trial.align_by, dofs=trial.dofs, trial=trial.name)
    _, f_on, _ = align(final, trial.measured(), by=trial.align_by, dofs=tuple(b_on), trial=trial.name)
    dofs = list(b_on)
    ncol = 3
    nrow = int(np.ceil(len(dofs) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(11, 3.0 * nrow), squeeze=False)
    for ax, d in zip(axes.flat, dofs):
        ax.plot(x, m_on[d], "k.", ms=3, label="measured")
        ax.plot(x, b_on[d], color="tab:red", lw=1.5, label="model before")
        ax.plot(x, f_on[d], color="tab:blue", lw=1.5, label="model after")
        ax.set_title(d.replace("_", " "), fontsize=10)
        ax.set_xlabel(trial.align_by.replace("_", " "))
        ax.set_ylabel(dof_unit(d))
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(dofs):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"{name} ({trial.role})")
    fig.tight_layout()
    png = f"loop_{Path(name).stem}.png"
    with atomic_path(out_dir / png) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return png


def write_loop_html(out_dir: str | Path, report: dict, curves: dict | None = None) -> Path:
    out_dir = Path(out_dir)
    rows = []
    for name, tr in report["trials"].items():
        for d, ba in tr["dofs"].items():
            rows.append(f"<tr><td>{html.escape(name)}</td><td>{tr['role']}</td><td>{d}</td>"
                        f"<td>{_fmt(ba['before'])}</td><td>{_fmt(ba['after'])}</td></tr>")
    cand = []
    for c in report["candidates"]:
        fitted = c.get("fitted", {})
        cand.append(f"<tr><td>{html.escape(c['effect'])}</td><td>{html.escape(str(c['target'] or ''))}</td>"
                    f"<td>{c['explained_fraction']:.3f}</td><td>{c.get('fit_explained_fraction', float('nan')):.3f}</td>"
                    f"<td>{'' if c.get('holdout_explained_fraction') is None else format(c['holdout_explained_fraction'], '.3f')}</td>"
                    f"<td>{html.escape(', '.join(f'{k}={v:.4g}' for k, v in fitted.items()))}</td></tr>")
    added = report["effects_added"]
    added_txt = ("<ul>" + "".join(f"<li>{html.escape(e['name'])} {html.escape(str(e['target'] or ''))}: "
                                  + ", ".join(f"{k} = {v:.4g} {e['units'][k]}" for k, v in e["params"].items()) + "</li>"
                                  for e in added) + "</ul>") if added else "<p>No effect is needed: the residual is at the noise level or no candidate explains it beyond the parameter penalty.</p>"
    imgs = []
    if curves is not None:
        for t in curves["trials"]:
            imgs.append(f'<figure><img src="{_plot(out_dir, t.name, t, curves["base"][t.name], curves["final"][t.name])}" '
                        f'alt="{html.escape(t.name)}" style="max-width:100%"></figure>')
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>kneeprep loop report</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;font-size:13px}}th{{background:#eee}}</style></head><body>
<h1>Closing the loop: model vs measured</h1>
<h2>Effects added</h2>{added_txt}
<p>Overlay: {html.escape(str(report.get('overlay')))} &middot; {report.get('n_simulations')} simulations &middot; {report.get('seconds', '')} s</p>
<h2>Error before and after (RMS [max, min] of model minus measured; deg, mm)</h2>
<table><tr><th>trial</th><th>role</th><th>DOF</th><th>before</th><th>after</th></tr>{''.join(rows)}</table>
<h2>Candidates (first round), ranked</h2>
<table><tr><th>effect</th><th>target</th><th>explained (linear)</th><th>explained (refit, fit trials)</th><th>explained (held out)</th><th>fitted</th></tr>{''.join(cand)}</table>
<h2>Model vs measured</h2>{''.join(imgs)}
</body></html>
"""
    dest = out_dir / "report.html"
    write_text_atomic(dest, page)
    return dest
