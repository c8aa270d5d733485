"""kneeprep command line.

    kneeprep build SPEC [--out DIR] [--until STAGE] [--force]
    kneeprep <stage> SPEC [--out DIR]            run one stage (images, segment, surfaces, mesh,
                                                  assemble, decks, solve, post, report)
    kneeprep solve DECK.kdeck [--out DIR]        run the bundled solver on one native deck
    kneeprep deck check FILE                     validate a native deck
    kneeprep validate SPEC                       check a specimen.yaml
    kneeprep status [--out DIR] SPEC             what ran, when, and what is stale
    kneeprep loop SPEC --measured FILE ...       close the loop with measured data
    kneeprep experiment laxity|sweep|study|...   the studies' experiments (docs/experiments.md)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import __version__
from .errors import KneeprepError
from .layout import STAGES, build_dir


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kneeprep", description="Specimen-specific knee models from images to validated simulations.")
    p.add_argument("--version", action="version", version=f"kneeprep {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    b = sub.add_parser("build", help="run every stage in order (cached)")
    b.add_argument("spec", help="specimen.yaml")
    b.add_argument("--out", help="build directory (default: results/<specimen id>)")
    b.add_argument("--until", choices=STAGES, help="stop after this stage")
    b.add_argument("--force", action="store_true", help="re-run stages even when up to date")
    b.add_argument("--quiet", action="store_true", help="no progress display")

    for st in STAGES:
        s = sub.add_parser(st, help=f"run the {st} stage only")
        s.add_argument("spec", help="specimen.yaml" + (" or a .kdeck file" if st == "solve" else ""))
        s.add_argument("--out", help="build directory (default: results/<specimen id>)")
        s.add_argument("--quiet", action="store_true")
        s.add_argument("--stamp", help="write a JSON stamp file when done (used by the Snakemake pipeline)")
        if st in ("solve", "post"):
            s.add_argument("--condition", help="only this condition")
            s.add_argument("--case", help="only this load case")

    d = sub.add_parser("deck", help="native deck tools")
    dsub = d.add_subparsers(dest="deck_cmd", required=True)
    dc = dsub.add_parser("check", help="validate a .kdeck file")
    dc.add_argument("file")

    v = sub.add_parser("validate", help="check a specimen.yaml and print what it starts from")
    v.add_argument("spec")

    stt = sub.add_parser("status", help="show the manifest of a build")
    stt.add_argument("spec")
    stt.add_argument("--out")

    lp = sub.add_parser("loop", help="compare with measured data, trace the residual to a missing effect, refit")
    lp.add_argument("spec")
    lp.add_argument("--measured", action="append", default=[], help="measured trial (CSV or .sto); repeatable")
    lp.add_argument("--holdout", action="append", default=[], help="held-out trial; repeatable")
    lp.add_argument("--case", help="load case the trials belong to")
    lp.add_argument("--condition", default="intact")
    lp.add_argument("--out", help="build directory (default: results/<specimen id>)")
    lp.add_argument("--effects", nargs="+", help="candidate effects (default: all registered; see docs/loop.md)")
    lp.add_argument("--structures", nargs="+", help="ligament structures for per-structure effects (default: all in the model)")
    lp.add_argument("--workers", type=int, default=2, help="parallel simulations (default 2)")
    lp.add_argument("--max-nfev", type=int, default=40, help="simulations per nonlinear refit at most")

    from .experiments import cli as _exp_cli
    _exp_cli.add_parsers(sub)
    return p


def _cmd_build(args) -> int:
    from .specimen import load_specimen
    from .stages import build
    spec = load_specimen(args.spec)
    out = build_dir(args.out, spec.id)
    status = build(spec, out, until=args.until, force=args.force, progress=not args.quiet)
    for k, v in status.items():
        print(f"  {k:<9} {v}")
    print(f"results in {out.resolve()}")
    return 0


def _cmd_stage(args) -> int:
    if args.cmd == "solve" and str(args.spec).endswith(".kdeck"):
        from .solver.run import solve_deck
        deck = Path(args.spec)
        out = Path(args.out) if args.out else deck.parent
        res = solve_deck(deck, out, progress=not args.quiet)
        print(f"{'complete' if res.complete else 'INCOMPLETE'}: {len(res.time)} frames -> {out / 'results.h5'}")
        if res.message:
            print(res.message)
        return 0 if res.complete else 1
    from .specimen import load_specimen
    from .stage_defs import STAGE_DEFS
    from .layout import Layout
    from .stages import SHOW_PROGRESS, run_stage
    SHOW_PROGRESS.set(not getattr(args, "quiet", False))
    spec = load_specimen(args.spec)
    out = build_dir(args.out, spec.id)
    st = STAGE_DEFS[args.cmd]
    layout = Layout.of(out)
    if not st.applies(spec):
        print(f"stage {args.cmd} does not apply to {spec.id} (it starts from {spec.starts_from})")
        status = "not applicable"
    elif args.cmd in ("solve", "post") and (args.condition or args.case):
        from .stage_defs import case_pairs, post_cases, solve_cases
        pairs = case_pairs(spec, args.condition, args.case)
        (post_cases if args.cmd == "post" else solve_cases)(spec, layout, pairs)
        status = "ran"
    else:
        run_stage(st, spec, layout)
        status = "ran"
        print(f"{args.cmd}: ok -> {layout.root}")
    if args.stamp:
        from .io_util import write_json_atomic
        write_json_atomic(args.stamp, {"stage": args.cmd, "specimen": spec.id, "status": status})
    return 0


def _cmd_deck(args) -> int:
    from .formats.check import check_deck
    problems = check_deck(args.file)
    if problems:
        print(f"{args.file}: {len(problems)} problem(s)")
        for pr in problems:
            print(f"  {pr}")
        return 1
    print(f"{args.file}: ok")
    return 0


def _cmd_validate(args) -> int:
    from .specimen import load_specimen
    spec = load_specimen(args.spec)
    print(f"{spec.path}: ok — specimen {spec.id} ({spec.side} knee), starts from {spec.starts_from}, "
          f"{len(spec.data.structures)} structures, {len(spec.data.cases)} load case(s)")
    return 0


def _cmd_status(args) -> int:
    from .layout import Layout
    from .specimen import load_specimen
    from .stage_defs import STAGE_DEFS
    from .stages import is_up_to_date, read_manifest
    spec = load_specimen(args.spec)
    L = Layout.of(build_dir(args.out, spec.id))
    man = read_manifest(L)
    for name in STAGES:
        st = STAGE_DEFS[name]
        rec = man.get("stages", {}).get(name)
        if not st.applies(spec):
            state = "not applicable"
        elif rec is None:
            state = "never run"
        elif rec.get("status") != "ok":
            state = f"FAILED: {rec.get('error')}"
        else:
            state = ("up to date" if is_up_to_date(st, spec, L, man) else "stale") + f" ({rec.get('seconds')} s, {rec.get('started')})"
        print(f"  {name:<9} {state}")
    return 0


def _cmd_loop(args) -> int:
    from .loop.run import run_loop_cli
    return run_loop_cli(args)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.cmd == "build":
            return _cmd_build(args)
        if args.cmd in STAGES:
            return _cmd_stage(args)
        if args.cmd == "deck":
            return _cmd_deck(args)
        if args.cmd == "validate":
            return _cmd_validate(args)
        if args.cmd == "status":
            return _cmd_status(args)
        if args.cmd == "loop":
            return _cmd_loop(args)
        if args.cmd == "experiment":
            from .experiments.cli import run as _exp_run
            return _exp_run(args)
    except KneeprepError as e:
        print(f"kneeprep: error: {e}", file=sys.stderr)
        return 1
    return 2


if __name__ == "__main__":
    sys.exit(main())
