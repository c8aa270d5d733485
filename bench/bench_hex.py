"""Benchmark of the hex8 internal-force kernel (kneeprep.solver.hex) and the
same block in CalculiX explicit (C3D8R), in one run on this machine.

Prints, for the orthotropic Fung meniscus material:
  ns per element per step (median and min of several repeats) for reduced and
  full integration, 1 thread and threaded (numba prange), 10k-100k elements,
  elements/nodes in random order and after ``hex.locality_order``;
  one full explicit step (kernel + central-difference update of the nodes);
  CalculiX 2.20 ``*DYNAMIC, EXPLICIT`` with C3D8R and the orthotropic
  engineering constants (*ORIENTATION) on the 10k block, time per element per
  increment from the difference of two runs of different length (so input
  parsing and setup cancel out), and the ratio.

Usage:  python bench/bench_hex.py [--quick] [--no-ccx] [--repeats N]
"""
from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

MEN = dict(E1=27.5, E2=27.5, E3=125.0, nu12=0.33, nu13=0.1, nu23=0.1, G12=12.5, G13=2.0,
           G23=2.0, c=1.0)
RHO = 1.5e-9


def block(nx, ny, nz, h=1.0):
    xs = [np.arange(k + 1) * h for k in (nx, ny, nz)]
    gx, gy, gz = np.meshgrid(*xs, indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()

    def nid(a, b, c):
        return (a * (ny + 1) + b) * (nz + 1) + c

    els = np.stack([nid(i, j, k), nid(i + 1, j, k), nid(i + 1, j + 1, k), nid(i, j + 1, k),
                    nid(i, j, k + 1), nid(i + 1, j, k + 1), nid(i + 1, j + 1, k + 1),
                    nid(i, j + 1, k + 1)], 1).astype(np.int64)
    return nodes, els


def axes():
    c, s = np.cos(0.5), np.sin(0.5)
    Ry = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    c, s = np.cos(0.4), np.sin(0.4)
    Rz = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    return Ry @ Rz


def permute(nodes, els, node_perm, elem_perm):
    inv = np.empty(len(nodes), dtype=np.int64)
    inv[node_perm] = np.arange(len(nodes))
    return nodes[node_perm], inv[els[elem_perm]]


def time_kernel(data, x, v, repeats):
    from kneeprep.solver import hex as H
    m = len(data.conn)
    f = np.zeros_like(x)
    H.internal_forces(data, x, v, f)  # compile / warm
    reps = max(2, int(2e6 // m))
    out, cpu = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        c = time.process_time()
        for _ in range(reps):
            H.internal_forces(data, x, v, f, check=False)
        out.append((time.perf_counter() - t) / reps / m * 1e9)
        cpu.append((time.process_time() - c) / reps / m * 1e9)
    return float(np.median(out)), float(np.min(out)), float(np.median(cpu))


def time_step(data, x, v, repeats):
    """Kernel plus a central-difference update of all nodes (numpy, in place)."""
    from kneeprep.solver import hex as H
    m = len(data.conn)
    inv_m = 1.0 / H.lumped_mass(data)[:, None]
    dt = 0.9 * H.stable_dt(data, x)[0]
    x = x.copy()
    v = v.copy()
    f = np.zeros_like(x)
    reps = max(2, int(1e6 // m))
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(reps):
            f[:] = 0.0
            H.internal_forces(data, x, v, f, check=False)
            f *= inv_m
            f *= dt
            v += f
            x += dt * v
        out.append((time.perf_counter() - t) / reps / m * 1e9)
    return float(np.median(out)), float(np.min(out))


def kernel_table(sizes, repeats):
    from kneeprep.model.model import HexBody, Material
    from kneeprep.solver import hex as H
    mat = Material("meniscus", "orthotropic_fung", RHO, dict(MEN))
    R = axes()
    rows = []
    rng = np.random.default_rng(0)
    for shape in sizes:
        nodes, els = block(*shape)
        m = len(els)
        variants = [("structured", nodes, els)]
        if m >= 50000:
            pn, pe = rng.permutation(len(nodes)), rng.permutation(m)
            n_r, e_r = permute(nodes, els, pn, pe)
            variants.append(("random order", n_r, e_r))
            variants.append(("renumbered", *permute(n_r, e_r, *H.locality_order(n_r, e_r))))
        for label, nd, el in variants:
            for integ in ("reduced", "full"):
                if integ == "full" and label != "structured":
                    continue
                for par in (False, True):
                    hb = HexBody("b", nd, el, "meniscus", np.repeat(R[None], m, 0), integration=integ)
                    d = H.prepare(hb, mat, parallel=par)
                    x = nd * 0.999 + 1e-3 * np.sin(nd)
                    v = np.cos(nd)
                    med, mn, cpu = time_kernel(d, np.ascontiguousarray(x), np.ascontiguousarray(v),
                                               repeats)
                    thr = H.numba.get_num_threads() if par else 1
                    rows.append((m, label, integ, thr, med, mn, cpu))
                    cpu_s = f", CPU {cpu:.1f}" if thr == 1 else f", CPU all threads {cpu:.1f}"
                    print(f"  {m:7d} el  {label:13s} {integ:7s} threads={thr}:  "
                          f"wall {med:7.1f} ns/el/step (min {mn:.1f}){cpu_s}", flush=True)
    return rows


def write_ccx_block(path, nodes, els, period, R, orthotropic=True):
    top = np.nonzero(nodes[:, 2] > nodes[:, 2].max() - 1e-9)[0]
    bot = np.nonzero(nodes[:, 2] < 1e-9)[0]
    L = ["*HEADING", "kneeprep bench_hex block", "*NODE, NSET=NALL"]
    L += [f"{i + 1}, {x:.10g}, {y:.10g}, {z:.10g}" for i, (x, y, z) in enumerate(nodes)]
    L.append("*ELEMENT, TYPE=C3D8R, ELSET=EALL")
    L += [f"{e + 1}, " + ", ".join(str(n + 1) for n in c) for e, c in enumerate(els)]
    for name, ids in (("NTOP", top), ("NBOT", bot)):
        L.append(f"*NSET, NSET={name}")
        L += [", ".join(str(i + 1) for i in ids[k:k + 16]) for k in range(0, len(ids), 16)]
    a, b = R[0], R[1]
    if orthotropic:
        L += ["*ORIENTATION, NAME=OR1, SYSTEM=RECTANGULAR", ", ".join(f"{q:.15g}" for q in (*a, *b)),
              "*SOLID SECTION, ELSET=EALL, MATERIAL=M1, ORIENTATION=OR1", "*MATERIAL, NAME=M1",
              "*ELASTIC, TYPE=ENGINEERING CONSTANTS",
              ", ".join(str(MEN[k]) for k in ("E1", "E2", "E3", "nu12", "nu13", "nu23", "G12", "G13")),
              str(MEN["G23"])]
    else:
        L += ["*SOLID SECTION, ELSET=EALL, MATERIAL=M1", "*MATERIAL, NAME=M1", "*ELASTIC", "125.0, 0.3"]
    L += ["*DENSITY", str(RHO),
          "*AMPLITUDE, NAME=RAMP", f"0., 0., {period:.6g}, 1.",
          "*STEP, INC=10000000", "*DYNAMIC, EXPLICIT", f"1e-7, {period:.6g}",
          "*BOUNDARY", "NBOT, 1, 3, 0.0", "*BOUNDARY, AMPLITUDE=RAMP", "NTOP, 3, 3, -0.001",
          "*END STEP"]
    path.write_text("\n".join(L) + "\n")


def run_ccx(workdir, nodes, els, period, R, orthotropic=True):
    write_ccx_block(workdir / "blk.inp", nodes, els, period, R, orthotropic)
    env = dict(os.environ, OMP_NUM_THREADS="1", CCX_NPROC_STIFFNESS="1", CCX_NPROC_RESULTS="1",
               CCX_NPROC_EQUATION_SOLVER="1")
    t = time.perf_counter()
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = subprocess.run([shutil.which("ccx"), "-i", "blk"], cwd=workdir, env=env,
                       capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    if r.returncode != 0 or "ERROR" in r.stdout:
        raise RuntimeError("ccx failed:\n" + r.stdout[-1500:] + r.stderr[-500:])
    dt = float(re.search(r"SELECTED time increment:\s*([0-9.eE+-]+)", r.stdout).group(1))
    return wall, cpu, dt


def ccx_bench(shape, repeats, orthotropic=True):
    nodes, els = block(*shape)
    m = len(els)
    R = axes()
    with tempfile.TemporaryDirectory() as td:
        wd = Path(td)
        _, _, dt = run_ccx(wd, nodes, els, 5e-6, R, orthotropic)
        n1, n2 = 50, 250
        per, per_cpu = [], []
        for _ in range(repeats):
            w1, c1, _ = run_ccx(wd, nodes, els, n1 * dt, R, orthotropic)
            w2, c2, _ = run_ccx(wd, nodes, els, n2 * dt, R, orthotropic)
            per.append((w2 - w1) / (n2 - n1) / m * 1e9)
            per_cpu.append((c2 - c1) / (n2 - n1) / m * 1e9)
    return m, dt, float(np.median(per)), per, float(np.median(per_cpu))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10k elements only")
    ap.add_argument("--no-ccx", action="store_true")
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args(argv)
    import numba

    from kneeprep.solver import hex as H
    print(f"machine: {os.cpu_count()} cpus, numba {numba.__version__}, {numba.get_num_threads()} "
          f"numba threads, load average {os.getloadavg()[0]:.1f} (shared box)")
    sizes = [(25, 20, 20)] if a.quick else [(25, 20, 20), (50, 40, 25), (50, 40, 50)]
    print("hex kernel, orthotropic Fung, bulk viscosity on (ns per element per call of "
          "internal_forces):")
    rows = kernel_table(sizes, a.repeats)
    from kneeprep.model.model import HexBody, Material
    nodes, els = block(25, 20, 20)
    hb = HexBody("b", nodes, els, "m", np.repeat(axes()[None], len(els), 0))
    mat = Material("meniscus", "orthotropic_fung", RHO, dict(MEN))
    full_step = {}
    for par in (False, True):
        d = H.prepare(hb, mat, parallel=par)
        med, mn = time_step(d, nodes.copy(), np.zeros_like(nodes), a.repeats)
        full_step[par] = med
        print(f"  explicit step (kernel + node update), 10000 el, threads="
              f"{numba.get_num_threads() if par else 1}: {med:.1f} ns/el/step (min {mn:.1f})")
    if a.no_ccx or shutil.which("ccx") is None:
        print("CalculiX: skipped")
        return
    m, dt, ccx_ns, per, ccx_cpu = ccx_bench((25, 20, 20), max(3, a.repeats // 2))
    print(f"CalculiX 2.20 *DYNAMIC, EXPLICIT, C3D8R orthotropic, {m} el, 1 thread, dt = {dt:.3g} s: "
          f"wall {ccx_ns:.0f} ns/el/increment (runs: {', '.join(f'{p:.0f}' for p in per)}), "
          f"CPU {ccx_cpu:.0f}")
    _, dti, iso_ns, iso_per, iso_cpu = ccx_bench((25, 20, 20), max(3, a.repeats // 2), False)
    print(f"CalculiX 2.20 same block, isotropic *ELASTIC (no orientation), dt = {dti:.3g} s: wall "
          f"{iso_ns:.0f} ns/el/increment (runs: {', '.join(f'{p:.0f}' for p in iso_per)}), CPU {iso_cpu:.0f}")
    sel = [r for r in rows if r[0] == m and r[1] == "structured" and r[2] == "reduced"]
    k1 = [r for r in sel if r[3] == 1][0]
    kt = [r for r in sel if r[3] > 1][0]
    print(f"ratio CalculiX / kneeprep per element per increment (10k el): kernel 1 thread wall "
          f"{ccx_ns / k1[4]:.1f}x, CPU {ccx_cpu / k1[6]:.1f}x; kernel threaded wall {ccx_ns / kt[4]:.1f}x; "
          f"explicit step 1 thread wall {ccx_ns / full_step[False]:.1f}x, threaded wall "
          f"{ccx_ns / full_step[True]:.1f}x")


if __name__ == "__main__":
    main()
