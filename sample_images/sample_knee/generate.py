"""Regenerate the sample specimen's synthetic CT, MR, landmarks and truth.json from the label map.

    python sample_images/sample_knee/generate.py [--out DIR]

Deterministic (fixed seed; see kneeprep.imaging.synth.SAMPLE). The label map
SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd next to this script is the ground truth.
"""
import argparse
from pathlib import Path

from kneeprep.imaging.synth import build_sample

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE), help="output folder (default: this folder)")
    args = ap.parse_args()
    truth = build_sample(HERE / "SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd", args.out)
    print("wrote", args.out, "ct", truth["ct_geometry"]["size"], "mr", truth["mr_geometry"]["size"])
