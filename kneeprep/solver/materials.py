"""Hyperelastic material laws for the hex8 kernel (total-Lagrangian form).

Every law is written as a strain energy W per unit *reference* volume (MPa =
N mm / mm^3) of the right Cauchy-Green tensor C = F^T F (or of the
Green-Lagrange strain E = (C - I) / 2) and J = det F.  The kernel asks for the
second Piola-Kirchhoff stress S = 2 dW/dC (MPa) in the element's local
material axes (rows of ``HexBody.element_axes``; axis 3 = fiber).

Laws (``Material.kind``)
------------------------
``linear_elastic`` (E, nu)
    St Venant-Kirchhoff: W = lam/2 tr(E)^2 + mu E:E, S = lam tr(E) I + 2 mu E.
    Its small-strain limit is Hooke's law; it is the geometrically exact
    extension (rotations are exact), but it softens in strong compression.
``neo_hookean`` (C10, D1)
    Abaqus form: W = C10 (J^(-2/3) I1 - 3) + (J - 1)^2 / D1, so mu = 2 C10 and
    bulk modulus K = 2 / D1.  S = 2 C10 J^(-2/3) (I - I1/3 C^-1)
    + (2/D1) J (J - 1) C^-1.
``orthotropic_fung`` (E1, E2, E3, nu12, nu13, nu23, G12, G13, G23, c [, K_vol])
    W = c/2 (exp(Q) - 1) + K_vol/2 g(J)^2,  Q = E:C0:E / c,
    g(J) = J - 1 - ln J,
    with the *full* Green-Lagrange strain E in the local axes and C0 the
    orthotropic small-strain stiffness built from the engineering constants
    (Abaqus convention: nu_ij = -eps_j / eps_i under uniaxial stress along i).
    c is a stress [MPa]: for E:C0:E << c the law is linear with stiffness C0
    (the small-strain limit reproduces the engineering constants exactly);
    it stiffens exponentially at strains where E:C0:E ~ c.
    S = exp(Q) C0:E + K_vol g(J) (J - 1) C^-1.
    Compressibility is that of C0 (the bulk response implied by the
    constants).  The extra term K_vol/2 g^2 ~ K_vol (J-1)^4 / 8 is of fourth
    order, so it leaves the small-strain moduli untouched, but it grows like
    (ln J)^2 and stops elements from inverting under strong compression
    (where a Green-strain law alone softens).  Default K_vol = the bulk
    modulus implied by C0 (1 / sum of the normal compliances); K_vol = 0
    switches it off.

Parameter vector ``p`` (float64, length ``NPARAM``) as stored in HexData:
  linear_elastic : p[0] = lam, p[1] = mu
  neo_hookean    : p[0] = C10, p[1] = 2/D1 (= K)
  orthotropic_fung: p[0..5] = C0_11, C0_22, C0_33, C0_12, C0_13, C0_23 (MPa),
                   p[6..8] = G12, G13, G23 (MPa), p[9] = c (MPa), p[10] = K_vol (MPa)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from kneeprep.errors import KneeprepError

LINEAR, NEO_HOOKEAN, FUNG = 0, 1, 2
KIND_CODES = {"linear_elastic": LINEAR, "neo_hookean": NEO_HOOKEAN, "orthotropic_fung": FUNG}
NPARAM = 16
_REQUIRED = {
    "linear_elastic": ("E", "nu"),
    "neo_hookean": ("C10", "D1"),
    "orthotropic_fung": ("E1", "E2", "E3", "nu12", "nu13", "nu23", "G12", "G13", "G23", "c"),
}


class MaterialError(KneeprepError):
    """A material's parameters are missing or physically inadmissible."""


@dataclass(frozen=True)
class MaterialConstants:
    """Kernel-ready constants of one material.

    kind: integer code (LINEAR, NEO_HOOKEAN, FUNG).
    params: (NPARAM,) float64, layout in the module docstring.
    density: tonne/mm^3.
    d_max: largest eigenvalue [MPa] of the small-strain stiffness acting on
        symmetric tensors (Mandel form: 3K and 2 mu for isotropic materials);
        bounds the element frequencies (stable time step).
    p_modulus: largest diagonal stiffness C_ii [MPa] (lam + 2 mu if
        isotropic), used for the dilatational wave speed of bulk viscosity and
        to scale the hourglass stiffness.
    """
    kind: int
    params: np.ndarray
    density: float
    d_max: float
    p_modulus: float


def orthotropic_stiffness(E1, E2, E3, nu12, nu13, nu23, G12, G13, G23) -> np.ndarray:
    """Orthotropic small-strain stiffness from engineering constants.

    Abaqus/CalculiX convention: nu_ij = -eps_j / eps_i for uniaxial stress
    along i, and nu_ij / E_i = nu_ji / E_j.

    Returns
    -------
    C : (6, 6) float, MPa, Voigt order 11, 22, 33, 12, 13, 23 with
        *engineering* shear strains (sigma = C @ [e11, e22, e33, g12, g13, g23]).

    Raises
    ------
    MaterialError if a modulus is not positive or the compliance is not
    positive definite.
    """
    for k, val in dict(E1=E1, E2=E2, E3=E3, G12=G12, G13=G13, G23=G23).items():
        if not val > 0:
            raise MaterialError(f"orthotropic material: {k} = {val} must be > 0 (MPa)")
    S = np.zeros((6, 6))
    S[0, 0], S[1, 1], S[2, 2] = 1 / E1, 1 / E2, 1 / E3
    S[0, 1] = S[1, 0] = -nu12 / E1
    S[0, 2] = S[2, 0] = -nu13 / E1
    S[1, 2] = S[2, 1] = -nu23 / E2
    S[3, 3], S[4, 4], S[5, 5] = 1 / G12, 1 / G13, 1 / G23
    if np.linalg.eigvalsh(S).min() <= 0:
        raise MaterialError(
            "orthotropic material: engineering constants give a compliance that is not positive "
            f"definite (E=({E1}, {E2}, {E3}), nu12={nu12}, nu13={nu13}, nu23={nu23})")
    return np.linalg.inv(S)


def material_constants(material) -> MaterialConstants:
    """Convert a :class:`kneeprep.model.model.Material` to kernel constants.

    Raises
    ------
    MaterialError naming the material and the missing/bad parameter.
    """
    kind = material.kind
    name = getattr(material, "name", "?")
    if kind not in KIND_CODES:
        raise MaterialError(f"material {name!r}: kind {kind!r} is not a deformable law; "
                            f"expected one of {sorted(KIND_CODES)}")
    pr = dict(material.params)
    missing = [k for k in _REQUIRED[kind] if k not in pr]
    if missing:
        raise MaterialError(f"material {name!r} ({kind}): missing parameter(s) {missing}")
    rho = float(material.density)
    if not rho > 0:
        raise MaterialError(f"material {name!r}: density {rho} must be > 0 (tonne/mm^3)")
    p = np.zeros(NPARAM)
    if kind == "linear_elastic":
        E, nu = float(pr["E"]), float(pr["nu"])
        if not (E > 0 and -1 < nu < 0.5):
            raise MaterialError(f"material {name!r}: need E > 0 and -1 < nu < 0.5, got E={E}, nu={nu}")
        lam = E * nu / ((1 + nu) * (1 - 2 * nu))
        mu = E / (2 * (1 + nu))
        p[0], p[1] = lam, mu
        d_max = max(3 * lam + 2 * mu, 2 * mu)
        pmod = lam + 2 * mu
    elif kind == "neo_hookean":
        C10, D1 = float(pr["C10"]), float(pr["D1"])
        if not (C10 > 0 and D1 > 0):
            raise MaterialError(f"material {name!r}: need C10 > 0 and D1 > 0 (incompressible "
                                f"D1 = 0 is not allowed in explicit dynamics), got C10={C10}, D1={D1}")
        mu, K = 2 * C10, 2 / D1
        p[0], p[1] = C10, K
        d_max = max(3 * K, 2 * mu)
        pmod = K + 4 * mu / 3
    else:
        C = orthotropic_stiffness(*(float(pr[k]) for k in _REQUIRED[kind][:9]))
        c = float(pr["c"])
        if not c > 0:
            raise MaterialError(f"material {name!r}: Fung scale c = {c} must be > 0 (MPa)")
        Sn = np.linalg.inv(C[:3, :3])
        k_implied = 1.0 / Sn.sum()
        kvol = float(pr.get("K_vol", k_implied))
        if kvol < 0:
            raise MaterialError(f"material {name!r}: K_vol = {kvol} must be >= 0 (MPa)")
        p[0:6] = C[0, 0], C[1, 1], C[2, 2], C[0, 1], C[0, 2], C[1, 2]
        p[6:9] = C[3, 3], C[4, 4], C[5, 5]
        p[9], p[10] = c, kvol
        d_max = max(np.linalg.eigvalsh(C[:3, :3]).max(), 2 * C[3, 3], 2 * C[4, 4], 2 * C[5, 5])
        pmod = float(np.max(np.diag(C)[:3]))
    return MaterialConstants(KIND_CODES[kind], p, rho, float(d_max), float(pmod))


@njit(cache=True, inline="always", error_model="numpy")
def pk2_stress(kind, p, c11, c22, c33, c12, c13, c23, J):
    """Strain energy and second Piola-Kirchhoff stress of the law ``kind``.

    Parameters
    ----------
    kind : int code; p : (NPARAM,) params
    c11..c23 : components of C = F^T F in the local axes (symmetric)
    J : det F (> 0 for the logarithmic/power terms)

    Returns
    -------
    (W, S11, S22, S33, S12, S13, S23): W in MPa per reference volume, S in MPa.
    """
    e11 = 0.5 * (c11 - 1.0)
    e22 = 0.5 * (c22 - 1.0)
    e33 = 0.5 * (c33 - 1.0)
    e12 = 0.5 * c12
    e13 = 0.5 * c13
    e23 = 0.5 * c23
    if kind == 0:
        lam = p[0]
        mu = p[1]
        tr = e11 + e22 + e33
        W = 0.5 * lam * tr * tr + mu * (e11 * e11 + e22 * e22 + e33 * e33
                                        + 2.0 * (e12 * e12 + e13 * e13 + e23 * e23))
        return (W, lam * tr + 2.0 * mu * e11, lam * tr + 2.0 * mu * e22, lam * tr + 2.0 * mu * e33,
                2.0 * mu * e12, 2.0 * mu * e13, 2.0 * mu * e23)
    # inverse of C from its adjugate, det C = J^2
    a11 = c22 * c33 - c23 * c23
    a22 = c11 * c33 - c13 * c13
    a33 = c11 * c22 - c12 * c12
    a12 = c13 * c23 - c12 * c33
    a13 = c12 * c23 - c13 * c22
    a23 = c12 * c13 - c11 * c23
    idet = 1.0 / (J * J)
    if kind == 1:
        C10 = p[0]
        K = p[1]
        i1 = c11 + c22 + c33
        jm23 = J ** (-2.0 / 3.0)
        W = C10 * (jm23 * i1 - 3.0) + 0.5 * K * (J - 1.0) * (J - 1.0)
        g = 2.0 * C10 * jm23
        h = K * J * (J - 1.0) * idet - g * i1 / 3.0 * idet
        return (W, g + h * a11, g + h * a22, g + h * a33, h * a12, h * a13, h * a23)
    # orthotropic Fung
    s11 = p[0] * e11 + p[3] * e22 + p[4] * e33
    s22 = p[3] * e11 + p[1] * e22 + p[5] * e33
    s33 = p[4] * e11 + p[5] * e22 + p[2] * e33
    s12 = 2.0 * p[6] * e12
    s13 = 2.0 * p[7] * e13
    s23 = 2.0 * p[8] * e23
    c = p[9]
    q = (e11 * s11 + e22 * s22 + e33 * s33 + 2.0 * (e12 * s12 + e13 * s13 + e23 * s23)) / c
    eq = math.exp(q)
    W = 0.5 * c * (eq - 1.0)
    kv = p[10]
    if kv != 0.0:
        gj = J - 1.0 - math.log(J)
        W += 0.5 * kv * gj * gj
        h = kv * gj * (J - 1.0) * idet
    else:
        h = 0.0
    return (W, eq * s11 + h * a11, eq * s22 + h * a22, eq * s33 + h * a33,
            eq * s12 + h * a12, eq * s13 + h * a13, eq * s23 + h * a23)


@njit(cache=True, inline="always", error_model="numpy")
def tangent_bound(kind, p, d_max, c11, c22, c33, c12, c13, c23, J):
    """Estimate [MPa] of the largest eigenvalue of the material tangent dS/dE
    at the current state, used by the stable time step.

    linear_elastic: exact (constant tangent, d_max).
    orthotropic_fung: exp(Q) (d_max + 2 |C0:E|^2 / c), a strict bound of the
    Fung part (its tangent is exp(Q) (C0 + 2/c (C0:E) (x) (C0:E))), plus the
    bulk term's K_vol |d^2 (g^2/2) / dJ^2| J^2 (zero at J = 1).
    neo_hookean: d_max scaled by max(1, J^-2) (an estimate: the volumetric
    tangent grows as the element compresses).
    """
    if kind == 0:
        return d_max
    if kind == 1:
        s = 1.0 / (J * J)
        return d_max * (s if s > 1.0 else 1.0)
    e11 = 0.5 * (c11 - 1.0)
    e22 = 0.5 * (c22 - 1.0)
    e33 = 0.5 * (c33 - 1.0)
    e12 = 0.5 * c12
    e13 = 0.5 * c13
    e23 = 0.5 * c23
    s11 = p[0] * e11 + p[3] * e22 + p[4] * e33
    s22 = p[3] * e11 + p[1] * e22 + p[5] * e33
    s33 = p[4] * e11 + p[5] * e22 + p[2] * e33
    s12 = 2.0 * p[6] * e12
    s13 = 2.0 * p[7] * e13
    s23 = 2.0 * p[8] * e23
    c = p[9]
    q = (e11 * s11 + e22 * s22 + e33 * s33 + 2.0 * (e12 * s12 + e13 * s13 + e23 * s23)) / c
    n2 = s11 * s11 + s22 * s22 + s33 * s33 + 2.0 * (s12 * s12 + s13 * s13 + s23 * s23)
    t = math.exp(q) * (d_max + 2.0 * n2 / c)
    kv = p[10]
    if kv != 0.0:
        # d2/dJ2 of g^2/2 with g = J - 1 - ln J: (1 - 1/J)^2 + g / J^2
        gj = J - 1.0 - math.log(J)
        # times |C^-1|^2 ~ 3 / J^(4/3) for the C^-1 (x) C^-1 direction
        t += 3.0 * kv * ((1.0 - 1.0 / J) ** 2 + gj / (J * J)) * J ** (2.0 / 3.0)
    return t
