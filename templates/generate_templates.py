"""Regenerate kneeprep's hex templates (templates/<structure>.vtu + .json) from the parameters
in templates/template_params.json.  Run: python templates/generate_templates.py

Every template is in the template frame of a RIGHT knee (x anterior, y superior, z lateral, mm);
the morphing mirrors it for a left knee.  Dimensions are round figures of adult knees (roughly
the size of the lenhart2015 / pyMSKT structures); the morphing fits them to each specimen.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def build_all(params: dict):
    from kneeprep.geometry import templates as T
    out = {}
    for name, p in params.items():
        p = dict(p)
        kind = p.pop("kind")
        fn = {"plate": T.plate_template, "meniscus": T.meniscus_template,
              "sheet": T.sheet_template}[kind]
        out[name] = fn(name, **p)
    return out


def main(argv=None) -> int:
    from kneeprep.geometry import templates as T
    params = json.loads((HERE / "template_params.json").read_text())["templates"]
    for name, t in build_all(params).items():
        sj = T.hex_corner_jacobians(t.nodes, t.elements).min()
        T.write_template(t, HERE / f"{name}.vtu")
        print(f"{name}: {len(t.nodes)} nodes, {len(t.elements)} hex8, min scaled Jacobian {sj:.3f},"
              f" parts {', '.join(t.face_parts)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
