"""Cross-check of the hex8 kernel against CalculiX (ccx) on a small static block.

A distorted 4 x 3 x 3 hex block compressed by a prescribed displacement of its
top face, at a strain of 1e-5 (so that geometric nonlinearity, which the
total-Lagrangian kernel has and a linear *STATIC step has not, stays below
1e-4; at 1e-3 strain the two differ by 0.2-0.5 % for that reason alone).
"clamped": bottom fixed, top laterally free -- a non-uniform field with
bulging and, for the rotated orthotropic axes, shear coupling.
"roller": bottom and top only normally constrained -- a uniform stress field,
used for C3D8R on the undistorted mesh, because (a) hourglass control differs
between codes (CalculiX's is much softer than kneeprep's default kappa; the
clamped C3D8R block differs by 3 % in force with kappa = 0.05) and (b)
CalculiX's C3D8R does not reproduce the uniform field on the distorted mesh
(1 % non-uniform displacement, its C3D8 and kneeprep's reduced element do:
2e-6), so only the undistorted C3D8R case isolates the orthotropic material
and orientation handling.
CalculiX solves it with *STATIC (C3D8 or C3D8R, isotropic or orthotropic
engineering constants with a rotated *ORIENTATION); kneeprep's kernel is
solved statically by Newton iterations with a finite-difference tangent of
``hex.internal_forces``.  The reaction force and the displacement field must
agree within 1 %.
"""
import os
import shutil
import subprocess

import numpy as np
import pytest

from kneeprep.model.model import HexBody, Material
from kneeprep.solver import hex as H

MEN = dict(E1=27.5, E2=27.5, E3=125.0, nu12=0.33, nu13=0.1, nu23=0.1, G12=12.5, G13=2.0, G23=2.0)
SIZE = (4.0, 3.0, 3.0)
DELTA = 3e-5  # mm, strain 1e-5


def _block(nx=4, ny=3, nz=3, distort=0.15, seed=12):
    xs = [np.linspace(0, s, k + 1) for s, k in zip(SIZE, (nx, ny, nz))]
    gx, gy, gz = np.meshgrid(*xs, indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)

    def nid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    els = np.array([[nid(i, j, k), nid(i + 1, j, k), nid(i + 1, j + 1, k), nid(i, j + 1, k),
                     nid(i, j, k + 1), nid(i + 1, j, k + 1), nid(i + 1, j + 1, k + 1),
                     nid(i, j + 1, k + 1)]
                    for i in range(nx) for j in range(ny) for k in range(nz)], dtype=np.int64)
    rng = np.random.default_rng(seed)
    h = np.array(SIZE) / np.array([nx, ny, nz])
    for d in range(3):
        inner = (nodes[:, d] > 1e-9) & (nodes[:, d] < SIZE[d] - 1e-9)
        nodes[inner, d] += distort * h[d] * rng.uniform(-1, 1, inner.sum())
    return nodes, els


def _axes():
    """Local axes (rows): fiber axis 3 tilted in the x-z plane, then rotated about z."""
    c, s = np.cos(0.5), np.sin(0.5)
    Ry = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    c, s = np.cos(0.4), np.sin(0.4)
    Rz = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    return Ry @ Rz


def _write_inp(path, nodes, els, eltype, material, R, bc):
    top = np.nonzero(nodes[:, 2] > SIZE[2] - 1e-9)[0]
    bot = np.nonzero(nodes[:, 2] < 1e-9)[0]
    n0, nx = _roller_nodes(nodes)
    L = ["*HEADING", "kneeprep hex cross-check", "*NODE, NSET=NALL"]
    L += [f"{i + 1}, {x:.12g}, {y:.12g}, {z:.12g}" for i, (x, y, z) in enumerate(nodes)]
    L.append(f"*ELEMENT, TYPE={eltype}, ELSET=EALL")
    L += [f"{e + 1}, " + ", ".join(str(n + 1) for n in conn) for e, conn in enumerate(els)]
    for name, ids in (("NTOP", top), ("NBOT", bot), ("N0", [n0]), ("NX", [nx])):
        L.append(f"*NSET, NSET={name}")
        L += [", ".join(str(i + 1) for i in ids[k:k + 8]) for k in range(0, len(ids), 8)]
    if material.kind == "orthotropic_fung":
        a, b = R[0], R[1]
        L.append("*ORIENTATION, NAME=OR1, SYSTEM=RECTANGULAR")
        L.append(", ".join(f"{v:.15g}" for v in (*a, *b)))
        L.append("*SOLID SECTION, ELSET=EALL, MATERIAL=M1, ORIENTATION=OR1")
        L += ["*MATERIAL, NAME=M1", "*ELASTIC, TYPE=ENGINEERING CONSTANTS"]
        p = material.params
        L.append(", ".join(f"{p[k]:.12g}" for k in ("E1", "E2", "E3", "nu12", "nu13", "nu23",
                                                     "G12", "G13")))
        L.append(f"{p['G23']:.12g}")
    else:
        L += ["*SOLID SECTION, ELSET=EALL, MATERIAL=M1", "*MATERIAL, NAME=M1", "*ELASTIC",
              f"{material.params['E']:.12g}, {material.params['nu']:.12g}"]
    fix = ["NBOT, 1, 3, 0.0"] if bc == "clamped" else ["NBOT, 3, 3, 0.0", "N0, 1, 2, 0.0", "NX, 2, 2, 0.0"]
    L += ["*STEP", "*STATIC", "*BOUNDARY", *fix, f"NTOP, 3, 3, {-DELTA:.12g}",
          "*NODE PRINT, NSET=NTOP", "RF", "*NODE PRINT, NSET=NALL", "U", "*END STEP"]
    path.write_text("\n".join(L) + "\n")
    return top, bot


def _roller_nodes(nodes):
    """The node at the origin and the node at (Lx, 0, 0): rigid-motion constraints."""
    n0 = int(np.argmin(np.linalg.norm(nodes, axis=1)))
    nx = int(np.argmin(np.linalg.norm(nodes - [SIZE[0], 0, 0], axis=1)))
    return n0, nx


def _parse_dat(path, n):
    """Node-wise blocks of the .dat: {'forces': (n,3), 'displacements': (n,3)} (NaN if absent)."""
    out = {"forces": np.full((n, 3), np.nan), "displacements": np.full((n, 3), np.nan)}
    cur = None
    for line in path.read_text().splitlines():
        s = line.strip()
        if s.startswith("forces (fx,fy,fz)"):
            cur = "forces"
            continue
        if s.startswith("displacements (vx,vy,vz)"):
            cur = "displacements"
            continue
        tok = s.split()
        if cur and len(tok) == 4:
            try:
                node = int(tok[0])
                out[cur][node - 1] = [float(t) for t in tok[1:]]
            except ValueError:
                cur = None
        elif s and cur and not tok[0].lstrip("-").replace(".", "").isdigit():
            cur = None
    return out


def _run_ccx(tmp_path, nodes, els, eltype, material, R, bc):
    inp = tmp_path / "block.inp"
    top, bot = _write_inp(inp, nodes, els, eltype, material, R, bc)
    env = dict(os.environ, OMP_NUM_THREADS="1", CCX_NPROC_EQUATION_SOLVER="1")
    r = subprocess.run([shutil.which("ccx"), "-i", "block"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = _parse_dat(tmp_path / "block.dat", len(nodes))
    return res, top, bot


def _solve_kernel(nodes, els, integration, material, R, bc):
    hb = HexBody("block", nodes, els, "m", np.repeat(R[None], len(els), 0), integration=integration)
    d = H.prepare(hb, material, bulk_viscosity=(0.0, 0.0))
    top = nodes[:, 2] > SIZE[2] - 1e-9
    bot = nodes[:, 2] < 1e-9
    fixed = np.zeros(nodes.shape, bool)
    if bc == "clamped":
        fixed[bot] = True
    else:
        n0, nx = _roller_nodes(nodes)
        fixed[bot, 2] = True
        fixed[n0, :2] = True
        fixed[nx, 1] = True
    fixed[top, 2] = True
    x = nodes.copy()
    x[top, 2] -= DELTA
    free = np.nonzero(~fixed.ravel())[0]

    def fint(xx):
        f = np.zeros_like(xx)
        H.internal_forces(d, xx, np.zeros_like(xx), f)
        return f

    hs = 1e-7
    for it in range(15):
        f = fint(x)
        r = f.ravel()[free]
        if it == 0:
            r0 = np.abs(r).max()
        elif np.abs(r).max() < 1e-9 * r0:  # at the rounding floor
            break
        if it < 3:  # Newton tangent for the first iterations, then kept (modified Newton)
            K = np.empty((len(free), len(free)))
            for k, dof in enumerate(free):
                xp = x.copy()
                xp.ravel()[dof] += hs
                xm = x.copy()
                xm.ravel()[dof] -= hs
                K[:, k] = (fint(xp).ravel()[free] - fint(xm).ravel()[free]) / (2 * hs)
        x.ravel()[free] -= np.linalg.solve(K, r)
    else:
        raise AssertionError("static kernel solve did not converge")
    return x - nodes, -fint(x)  # displacements, reactions (external force = -internal)


ISO = Material("iso", "linear_elastic", 1e-9, dict(E=10.0, nu=0.3))
FUNG = Material("men", "orthotropic_fung", 1.5e-9, dict(MEN, c=1.0))
CASES = [  # element type, kernel integration, boundary conditions, mesh distortion, material
    ("C3D8", "full", "clamped", 0.15, ISO),
    ("C3D8", "full", "clamped", 0.15, FUNG),
    ("C3D8R", "reduced", "roller", 0.0, FUNG),
]


@pytest.mark.ccx
@pytest.mark.parametrize("eltype,integration,bc,distort,material", CASES,
                         ids=["C3D8-iso-clamped", "C3D8-fung-clamped", "C3D8R-fung-roller"])
def test_block_matches_calculix(tmp_path, eltype, integration, bc, distort, material):
    nodes, els = _block(distort=distort)
    R = _axes()
    res, top, bot = _run_ccx(tmp_path, nodes, els, eltype, material, R, bc)
    u_k, rf_k = _solve_kernel(nodes, els, integration, material, R, bc)
    rf_c = res["forces"][top]
    assert np.all(np.isfinite(rf_c)), "could not read the reaction forces from block.dat"
    Fz_c, Fz_k = rf_c[:, 2].sum(), rf_k[top, 2].sum()
    assert Fz_c < 0
    # 1 % is the requirement; the measured agreement is ~5e-5 (see docs/solver-hex.md)
    assert Fz_k == pytest.approx(Fz_c, rel=1e-3)
    # the whole displacement field (lateral bulging, shear coupling of the rotated axes)
    u_c = res["displacements"]
    assert np.all(np.isfinite(u_c))
    lat = np.abs(u_c[:, :2]).max()
    assert lat > 0.05 * DELTA  # a non-trivial lateral field to compare
    assert np.abs(u_k - u_c).max() <= 1e-3 * np.abs(u_c).max()
    assert np.abs(u_k[:, :2] - u_c[:, :2]).max() <= 1e-3 * lat
