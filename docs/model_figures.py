"""Regenerate the figures and numbers quoted in docs/model.md.

    /work/venv/bin/python docs/model_figures.py          # figure + SIMM numbers (seconds)
    /work/venv/bin/python docs/model_figures.py --peer   # + the peer anterior-laxity run (minutes)

Writes docs/model_blankevoort_opensim.png (kneeprep Blankevoort law vs OpenSim's
Blankevoort1991Ligament, strain -0.05..0.2) and prints the SIMM reference-strain comparison of the
lenhart2015 knee.
"""
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def opensim_curve(strains, k, e_t, L0=0.05):
    import opensim as osim
    m = osim.Model()
    b = osim.Body("b", 1.0, osim.Vec3(0), osim.Inertia(1))
    m.addBody(b)
    j = osim.SliderJoint("j", m.getGround(), b)
    m.addJoint(j)
    lig = osim.Blankevoort1991Ligament("lig", m.getGround(), osim.Vec3(0), b, osim.Vec3(0))
    lig.set_linear_stiffness(k)
    lig.set_slack_length(L0)
    lig.set_transition_strain(e_t)
    m.addForce(lig)
    s = m.initSystem()
    e_out, f_out = [], []
    for e in strains:
        j.getCoordinate().setValue(s, L0 * (1 + e))
        m.realizeVelocity(s)
        e_out.append(lig.getStrain(s))
        f_out.append(lig.getTotalForce(s))
    return np.array(e_out), np.array(f_out)


def main():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kneeprep.model.ligaments import blankevoort_force, transition_strain
    k, e_l = 820.0, 0.03
    strains = np.linspace(-0.05, 0.2, 501)
    eps, f_os = opensim_curve(strains, k, transition_strain(e_l))
    f = blankevoort_force(eps, k, e_l)
    nz = f_os > 0
    rel = np.abs(f[nz] - f_os[nz]) / f_os[nz]
    _, f_trap = opensim_curve(strains, k, e_l)  # the trap: e_l passed as OpenSim's transition strain
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(eps, f_os, "k-", lw=3, alpha=0.4, label="OpenSim Blankevoort1991Ligament (e_t = 0.06)")
    ax[0].plot(eps, f, "r--", label="kneeprep blankevoort_force (e_l = 0.03)")
    ax[0].plot(eps, f_trap, "b:", label="OpenSim with e_t = 0.03 (the trap)")
    ax[0].axvline(2 * e_l, color="0.6", lw=0.8)
    ax[0].set_xlabel("strain [-]"); ax[0].set_ylabel("force [N] (k = 820 N/strain)"); ax[0].legend(fontsize=8)
    ax[1].semilogy(eps[nz], np.maximum(rel, 1e-18), "r.")
    ax[1].axhline(1e-9, color="k", lw=0.8)
    ax[1].set_xlabel("strain [-]"); ax[1].set_ylabel("relative difference (exact 0 drawn at 1e-18)"); ax[1].set_title(f"max {rel.max():.1e}")
    fig.tight_layout()
    fig.savefig(HERE / "model_blankevoort_opensim.png", dpi=110)
    print(f"OpenSim comparison: {nz.sum()} loaded points, max relative difference {rel.max():.2e}")

    from kneeprep.model.assemble import LENHART2015_DIR, build_lenhart2015_model
    from kneeprep.model.library import read_ligament_table
    from kneeprep.model.ligaments import spring_strain
    model = build_lenhart2015_model()
    table = {r.bundle: r for r in read_ligament_table(LENHART2015_DIR / "ligaments" / "ligaments_lenhart2015.csv")}
    un, wr = [], []
    for s in model.springs:
        r = table[s.name]
        (wr if r.wrap_objects else un).append((s.name, spring_strain(s), r.reference_strain, r.wrap_objects))
    d = np.array([a - b for _, a, b, _ in un])
    print(f"unwrapped bundles: {len(un)}, |diff| max {np.abs(d).max():.4f}, "
          f"{(np.abs(d) <= 0.002).sum()} within 0.002; worst:",
          [(n, round(a - b, 4)) for n, a, b, _ in un if abs(a - b) > 0.002])
    others = [x for x in un if abs(x[1] - x[2]) <= 0.002]
    print(f"  max |diff| without lPFL4: {max(abs(a - b) for _, a, b, _ in others):.2e}")
    print("wrapped bundles (straight spring vs SIMM reference strain):")
    for n, a, b, w in wr:
        print(f"  {n:7s} {w:10s} straight {a:+.4f}  SIMM {b:+.4f}  diff {a - b:+.4f}")


def peer_anterior_laxity():
    """Run the lenhart2015 peer anterior-laxity protocol (intact and ACL-deficient) with the bundled
    solver and print the tibial origin in the femur frame next to COMAK's knee_tx/ty/tz."""
    import csv

    from kneeprep.model.assemble import LENHART2015_DIR, build_lenhart2015_model
    from kneeprep.model.conditions import apply_condition
    from kneeprep.model.loads import make_case
    from kneeprep.model.params import ConditionParams
    from kneeprep.solver.run import run_model
    ref = LENHART2015_DIR / "reference_simulations" / "anterior_laxity"
    base = build_lenhart2015_model()
    for cond, fname in (("intact", "healthy_states.csv"), ("acl_deficient", "acld_states.csv")):
        m = make_case(base, {"kind": "anterior_laxity_peer", "name": "peer", "load_file": str(ref / "external_loads.csv")})
        m = apply_condition(m, ConditionParams(name=cond, preset=cond))
        res = run_model(m, progress=False, write_vtk=False)
        T = res.body_poses[:, res.body_names.index("tibia")]
        rows = [r for r in csv.reader(open(ref / fname)) if not r[0].startswith("#")]
        a = np.array(rows[1:], float)
        print(cond)
        for t in (1.5, 2.0, 2.5, 3.0):
            i, j = np.argmin(abs(res.time - t)), np.argmin(abs(a[:, 0] - t))
            print(f"  t={t}: kneeprep tibial origin {np.round(T[i, :3, 3], 2)} mm | COMAK knee_t[xyz] {np.round(a[j, 4:7], 2)} mm")


if __name__ == "__main__":
    import sys
    main()
    if "--peer" in sys.argv:
        peer_anterior_laxity()
