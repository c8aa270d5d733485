"""``kneeprep experiment ...`` sub-commands (wired into kneeprep/cli.py by the integrator).

    kneeprep experiment laxity        [--source S] --out DIR [--dofs ap,vv,ie] [--flexion 0,30,60,90]
                                      [--conditions intact,acl_deficient] [--timing full|fast] [--jobs N]
    kneeprep experiment passive-flexion [--source S] --out DIR [--conditions ...] [--max-flexion 90]
    kneeprep experiment gait          [--source S] --out DIR [--conditions ...] [--profile CSV]
    kneeprep experiment dynamic-mri   [--source S] --out DIR --protocol kfec_*.csv [--measured FILE]
    kneeprep experiment sweep         [--source S] --out DIR [--pcl 1,0.9,...] [--hamstrings 1,...,0.6]
    kneeprep experiment study         [--source S] --out DIR [--timing full|fast] [--jobs N]
    kneeprep experiment conditions    acl|pcl|hamstrings     (print the expanded condition names)

``--source``: ``lenhart2015`` (default), a base ``.kdeck``, a build directory or a specimen .yaml.
Conditions on the command line: ``intact``, ``acl_deficient``, ``pcl_residual=<fraction>``,
``hamstrings=<fraction>`` (comma separated).
"""
from __future__ import annotations

import json

from ..errors import KneeprepError
from ..model.params import ConditionParams

COMMANDS = ("laxity", "passive-flexion", "gait", "dynamic-mri", "sweep", "study", "conditions")


def _floats(s: str) -> list[float]:
    try:
        return [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise KneeprepError(f"expected comma-separated numbers, got {s!r}") from None


def parse_conditions(s: str) -> list[ConditionParams]:
    """``intact,acl_deficient,pcl_residual=0.3,hamstrings=0.8`` -> ConditionParams (names
    ``pcl_residual_0.3`` ...)."""
    out = []
    for tok in [t.strip() for t in s.split(",") if t.strip()]:
        if "=" in tok:
            preset, v = tok.split("=", 1)
            try:
                val = float(v)
            except ValueError:
                raise KneeprepError(f"condition {tok!r}: {v!r} is not a number") from None
            if preset not in ("pcl_residual", "hamstrings"):
                raise KneeprepError(f"condition {tok!r}: only pcl_residual=<f> and hamstrings=<f> take a value")
            out.append(ConditionParams(name=f"{preset}_{val:g}", preset=preset, value=val))
        elif tok in ("intact", "acl_deficient"):
            out.append(ConditionParams(name=tok, preset=tok))
        else:
            raise KneeprepError(f"condition {tok!r}: expected intact, acl_deficient, pcl_residual=<f>, hamstrings=<f>")
    if not out:
        raise KneeprepError("no conditions given")
    return out


def parse_changes(s: str) -> list:
    """``remove:POL,scale:LCL=0.5`` -> a list of ConditionChange (for ``--base-changes``)."""
    from ..model.params import ConditionChange
    out = []
    for tok in [t.strip() for t in s.split(",") if t.strip()]:
        action, _, rest = tok.partition(":")
        if action == "remove" and rest and "=" not in rest:
            out.append(ConditionChange(target=rest, action="remove"))
        elif action == "scale" and "=" in rest:
            target, v = rest.split("=", 1)
            try:
                f = float(v)
            except ValueError:
                raise KneeprepError(f"base change {tok!r}: {v!r} is not a number") from None
            if f < 0:
                raise KneeprepError(f"base change {tok!r}: the factor must be >= 0")
            out.append(ConditionChange(target=target, action="scale", factor=f))
        else:
            raise KneeprepError(f"base change {tok!r}: expected remove:<target> or scale:<target>=<factor>")
    return out


def apply_base_changes(base, changes: list):
    """``base`` with ``changes`` applied (a deep copy), recorded in ``meta['base_changes']``; the
    conditions and calibrations of an experiment then start from this model."""
    if not changes:
        return base
    from ..model.conditions import apply_condition
    m = apply_condition(base, ConditionParams(name="base", changes=changes))
    m.meta.pop("condition", None)
    m.meta["base_changes"] = ",".join(f"{c.action}:{c.target}" + (f"={c.factor:g}" if c.action == "scale" else "")
                                      for c in changes)
    return m


def add_parsers(subparsers) -> None:
    """Add the ``experiment`` command (with its sub-commands) to an argparse subparsers object."""
    e = subparsers.add_parser("experiment", help="run the studies' experiments (laxity, gait sweeps, ...)")
    esub = e.add_subparsers(dest="exp_cmd", required=True, metavar="EXPERIMENT")

    def common(p, conditions="intact"):
        p.add_argument("--source", default="lenhart2015",
                       help="lenhart2015 (default), a base .kdeck, a build directory or a specimen .yaml")
        p.add_argument("--out", required=True, help="output folder")
        p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
        p.add_argument("--dt", type=float, help="solver time step override [s]")
        if conditions is not None:
            p.add_argument("--conditions", default=conditions, help=f"comma separated (default {conditions})")
        p.add_argument("--base-changes", default="",
                       help="changes applied to the base model before everything else (calibrations "
                            "included), e.g. remove:POL,remove:PFL,scale:LCL=0.5: a sensitivity study")

    lx = esub.add_parser("laxity", help="AP/VV/IE laxity envelopes vs flexion, with literature bands")
    common(lx, "intact,acl_deficient")
    lx.add_argument("--dofs", default="ap,vv,ie")
    lx.add_argument("--flexion", default="0,30,60,90", help="deg")
    lx.add_argument("--timing", choices=("full", "fast"), default="full")
    lx.add_argument("--patella", action="store_true", help="keep the patella (default: tibiofemoral model)")

    pf = esub.add_parser("passive-flexion", help="passive flexion 0 -> max")
    common(pf)
    pf.add_argument("--max-flexion", type=float, default=90.0, help="deg")
    pf.add_argument("--patella", action="store_true", help="keep the patella")

    g = esub.add_parser("gait", help="knee-simulator gait (needs the patella)")
    common(g)
    g.add_argument("--profile", help="gait profile CSV (default: kneeprep's profile with a hamstring force)")

    dm = esub.add_parser("dynamic-mri", help="lenhart2015 dynamic-MRI flexion protocol")
    common(dm)
    dm.add_argument("--protocol", required=True, help="kfec_*.csv")
    dm.add_argument("--measured", help="measured trial (.sto body transforms or kinematics CSV) to overlay")

    sw = esub.add_parser("sweep", help="PCL residual and hamstring sweeps in the hamstring-loaded phase of gait")
    common(sw, None)
    sw.add_argument("--pcl", default="1,0.9,0.8,0.7,0.6,0.5,0.4,0.3,0.2,0.15", help="PCL residual fractions")
    sw.add_argument("--hamstrings", default="1,0.9,0.8,0.7,0.6", help="hamstring factors at --pcl-base ('' = none)")
    sw.add_argument("--pcl-base", type=float, default=0.15, help="PCL residual of the hamstring sweep")

    st = esub.add_parser("study", help="laxity + sweeps, written beside the studies' numbers")
    common(st, None)
    st.add_argument("--timing", choices=("full", "fast"), default="full")
    st.add_argument("--reuse", action="store_true", help="reuse finished experiments' summaries in --out")
    st.add_argument("--no-laxity", action="store_true")
    st.add_argument("--no-sweeps", action="store_true")

    c = esub.add_parser("conditions", help="print a sweep's expanded condition names (and its YAML)")
    c.add_argument("kind", choices=("acl", "pcl", "hamstrings"))


def run(args) -> int:
    """Run the experiment named by ``args.exp_cmd``; print the summary's key files; return 0."""
    from ..model.conditions import expand_conditions
    if args.exp_cmd == "conditions":
        from .sweeps import sweep_conditions
        conds = sweep_conditions(args.kind)
        for cnd in expand_conditions(conds):
            print(cnd.name)
        print("# specimen.yaml:\nconditions:")
        for cnd in conds:
            print("  - " + json.dumps(cnd.model_dump(exclude_defaults=True)))
        return 0
    from .runner import load_base_model
    opts = {"dt": args.dt} if getattr(args, "dt", None) else None
    patella = args.exp_cmd in ("gait", "dynamic-mri", "sweep", "study") or getattr(args, "patella", False)
    base = apply_base_changes(load_base_model(args.source, patella=patella), parse_changes(args.base_changes))
    conds = expand_conditions(parse_conditions(args.conditions)) if getattr(args, "conditions", None) else None
    if args.exp_cmd == "laxity":
        from .laxity import run_laxity
        s = run_laxity(base, args.out, dofs=tuple(args.dofs.split(",")), flexion_deg=_floats(args.flexion),
                       conditions=conds, timing=args.timing, solver_options=opts, jobs=args.jobs)
        for e in s["envelopes"]:
            print(f"{e['condition']:<15} {e['dof']}: " + "  ".join(
                f"{f:g} deg [{n:+.2f}, {p:+.2f}]" for f, n, p in zip(e["flexion_deg"], e["rel_neg"], e["rel_pos"])))
    elif args.exp_cmd == "passive-flexion":
        from .motions import run_passive_flexion
        s = run_passive_flexion(base, args.out, conditions=conds, max_flexion_deg=args.max_flexion,
                                solver_options=opts, jobs=args.jobs)
    elif args.exp_cmd == "gait":
        from .motions import run_gait
        s = run_gait(base, args.out, conditions=conds, profile=args.profile, solver_options=opts, jobs=args.jobs)
    elif args.exp_cmd == "dynamic-mri":
        from .motions import run_dynamic_mri
        s = run_dynamic_mri(base, args.out, args.protocol, conditions=conds, measured=args.measured,
                            solver_options=opts, jobs=args.jobs)
    elif args.exp_cmd == "sweep":
        from .sweeps import run_gait_sweeps
        s = run_gait_sweeps(base, args.out, pcl_values=_floats(args.pcl), hamstring_values=_floats(args.hamstrings),
                            pcl_residual=args.pcl_base, solver_options=opts, jobs=args.jobs)
        for r in s["pcl"] + s["hamstrings"]:
            print(f"{r['condition']:<24} anterior {r['tf_anterior_mm']:+7.2f} mm  posterior change "
                  f"{r['posterior_change_mm']:+6.2f} mm  contact change {r['contact_change_N']:+7.1f} N"
                  + (f"  SUBLUXED (tibia {r['max_separation_mm']:.0f} mm along superior)" if r.get("subluxed")
                     else "  (reference run subluxed)" if r.get("reference_subluxed")
                     else "  FAILED (see INCOMPLETE below)" if r.get("failed") else ""))
    elif args.exp_cmd == "study":
        from .study import run_study
        s = run_study(base, args.out, timing=args.timing, solver_options=opts, jobs=args.jobs, reuse=args.reuse,
                      laxity=not args.no_laxity, sweeps=not args.no_sweeps)
        for r in s["comparison"]:
            k = "" if r["kneeprep"] is None else f"{r['kneeprep']:.2f}"
            st = "" if r["study"] is None else f"{r['study']:g}"
            print(f"{r['figure'][:70]:<70} {r['condition']:<24} {k:>8} {st:>6} {r['unit']}")
    else:
        raise KneeprepError(f"unknown experiment {args.exp_cmd!r}")
    incomplete = [r for r in s.get("runs", []) if not r["complete"]]
    for r in incomplete:
        print(f"INCOMPLETE: {r['condition']}/{r['case']}: {r['message']}")
    print(f"results in {args.out}")
    return 0 if not incomplete else 1
