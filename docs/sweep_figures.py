"""Plot several PCL sweeps (``kneeprep experiment sweep --out DIR [--base-changes ...]``) on one pair
of axes beside the second study's figures: the sensitivity figure of docs/experiments.md.

    /work/venv/bin/python docs/sweep_figures.py OUT.png DIR[=label] DIR[=label] ...

Each DIR holds a ``gait_sweeps_summary.json``; the label defaults to its ``base_changes`` (or
"lenhart2015 as built").  Subluxed runs (tibia > 10 mm along the superior axis) are drawn as red
crosses: they are not a displacement effect; failed conditions (no result) are left out.  Prints
the plotted numbers.
"""
import json
import sys
from pathlib import Path

import numpy as np


def main(argv) -> int:
    if len(argv) < 2:
        print(__doc__)
        return 2
    out, specs = Path(argv[0]), argv[1:]
    from kneeprep.experiments.runner import pyplot, savefig
    from kneeprep.experiments.sweeps import (FIGURE_ALONE_PULLS, STUDY_HAMSTRING_REDUCTION_MM,
                                             STUDY_PCL_POSTERIOR_MM, alone_curve)
    plt = pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    alone_drawn = any_bad = False
    for n, spec in enumerate(specs):
        color = colors[n % len(colors)]
        d, _, label = spec.partition("=")
        s = json.loads((Path(d) / "gait_sweeps_summary.json").read_text())
        label = label or s.get("base_changes") or "lenhart2015 as built"
        for ax, rows, key, sign in ((a1, s["pcl"], "posterior_change_mm", 1.0),
                                    (a2, s["hamstrings"], "posterior_change_mm", -1.0)):
            if not rows:
                continue
            x = np.array([r["value"] for r in rows]) * 100
            y = sign * np.array([np.nan if r[key] is None else r[key] for r in rows], float)  # failed: None
            ref_bad = any(r.get("subluxed") for r in rows if r["value"] == 1.0)   # summaries before the flag
            bad = np.array([bool(r.get("subluxed") or r.get("reference_subluxed") or ref_bad) for r in rows])
            bad &= np.isfinite(y)
            o = np.argsort(x)
            ax.plot(x[o][~bad[o]], y[o][~bad[o]], "o-", color=color, label=label)
            if bad.any():
                any_bad = True
                ax.plot(x[bad], y[bad], "x", color="red", ms=10, mew=2)
            print(f"{label:<45} " + " ".join(f"{xv:g}%:{yv:+.2f}{'(SUBLUXED)' if b else ''}"
                                              for xv, yv, b in zip(x[o], y[o], bad[o])))
        if s.get("pcl_alone") and not alone_drawn:      # the quasi-static "PCL alone" curves of the first
            alone_drawn = True                             # sweep that has them
            for P, ls in zip(FIGURE_ALONE_PULLS, (":", "-.")):
                xa, ya = alone_curve(s["pcl_alone"], P)
                lab = (f"PCL alone, its intact load ({label}; quasi-static)" if P == "intact"
                       else f"PCL alone, {P:g} N pull ({label}; quasi-static)")
                a1.plot(xa, ya, ls, color="0.5", label=lab)
                print(f"{lab:<45} " + " ".join(f"{xv:g}%:{yv:+.2f}" for xv, yv in zip(xa[1:], ya[1:])))
    for ax, study in ((a1, STUDY_PCL_POSTERIOR_MM), (a2, STUDY_HAMSTRING_REDUCTION_MM)):
        ax.plot(np.array(list(study)) * 100, list(study.values()), "s--", color="0.3", label="second study")
        ax.invert_xaxis()
        ax.grid(alpha=0.3)
    if any_bad:
        a1.plot([], [], "x", color="red", ms=10, mew=2, label="subluxed (not a displacement)")
    a1.set_xlabel("PCL residual stiffness [%]")
    a1.set_ylabel("posterior tibial displacement increase\nvs PCL 100 %, gait 76-100 % mean [mm]")
    a2.set_xlabel("hamstring force at PCL 15 % [%]")
    a2.set_ylabel("reduction of posterior displacement\nvs hamstrings 100 % [mm]")
    a1.legend(fontsize=7)
    fig.suptitle("lenhart2015 rig gait, late swing: sensitivity of the PCL effect to the secondary restraints "
                 "and the posterior pull", fontsize=10)
    fig.tight_layout()
    savefig(fig, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
