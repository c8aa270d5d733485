"""Joints between rigid bodies (hinge, slider, point-on-line, ball) as sets of point locks.

A joint is built from *point locks*: ``prescribed_translation`` loads of magnitude 0, each of
which keeps one point of ``body`` on one point of ``relative_to`` (or of the ground, ``None``)
along one direction fixed in ``relative_to``'s frame.  The solver enforces every lock as a
velocity constraint with position-error correction (kneeprep.solver.loads.project_controls,
Gauss-Seidel together with the other controls), and its reaction force [N] (the impulse per
increment / dt, on ``body`` along +direction) is available in ``compiled.loads.force``.

Using only existing load kinds keeps joints in both deck formats and in ``deck check`` without
new schema; a rotation lock is two points on a lever of length ``arm`` (a couple), so no
angle measure with singularities is needed.  Degrees of freedom removed:

=================  ===========================================  ======
joint              locks                                        count
=================  ===========================================  ======
``ball``           point P, 3 directions                        3
``hinge``          P (3) + P + arm*axis (2 perpendicular)       5
``slider``         P (2 perp.) + P + arm*axis (2 perp.)         5
                   + P + arm*e1 (along e2)
``point_on_line``  P, 2 directions perpendicular to the line    2
=================  ===========================================  ======

Frames: every point and direction is in the model frame at the reference pose; directions are
fixed in ``relative_to``'s frame (they rotate with it).  Lock names are ``<joint>.<tag>`` so
reactions can be summed per joint (:func:`joint_reaction`).
"""
from __future__ import annotations

import numpy as np

from ..model.model import Load


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float).reshape(3)
    n = np.linalg.norm(v)
    if not n > 0:
        raise ValueError(f"joint direction must be non-zero, got {v}")
    return v / n


def perpendicular_pair(axis) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (3,) that with ``axis`` form a right-handed orthonormal triad (e1, e2, axis)."""
    a = _unit(axis)
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    e1 = _unit(helper - a * (helper @ a))
    return e1, np.cross(a, e1)


def point_lock(name: str, body: str, relative_to: str | None, point, direction, steps=()) -> Load:
    """One lock: ``point`` (mm) of ``body`` stays on the same point of ``relative_to`` along
    ``direction`` (unit, in relative_to's frame).  Returns a Load of kind prescribed_translation
    with magnitude 0."""
    return Load(name, "prescribed_translation", body, relative_to=relative_to, axis=_unit(direction),
                point=np.asarray(point, float).reshape(3).copy(), magnitude=0.0, amplitude=None,
                steps=list(steps))


def ball(name: str, body: str, relative_to: str | None, point, steps=()) -> list[Load]:
    """Spherical joint at ``point``: 3 locks along the model axes."""
    return [point_lock(f"{name}.{t}", body, relative_to, point, e, steps) for t, e in zip("xyz", np.eye(3))]


def hinge(name: str, body: str, relative_to: str | None, point, axis, arm: float = 50.0, steps=()) -> list[Load]:
    """Revolute joint through ``point`` about ``axis``: the point (3 locks) and a second point
    ``arm`` mm along the axis (2 locks perpendicular to it).  One DOF left: rotation about axis."""
    a = _unit(axis)
    e1, e2 = perpendicular_pair(a)
    p = np.asarray(point, float).reshape(3)
    q = p + arm * a
    return ball(name, body, relative_to, p, steps) + [point_lock(f"{name}.axis_e1", body, relative_to, q, e1, steps),
                                                       point_lock(f"{name}.axis_e2", body, relative_to, q, e2, steps)]


def slider(name: str, body: str, relative_to: str | None, point, axis, arm: float = 50.0, steps=()) -> list[Load]:
    """Prismatic joint along ``axis`` through ``point``: rotations and the two transverse
    translations locked (5 locks); translation along the axis left free."""
    a = _unit(axis)
    e1, e2 = perpendicular_pair(a)
    p = np.asarray(point, float).reshape(3)
    q = p + arm * a
    r = p + arm * e1
    return [point_lock(f"{name}.p_e1", body, relative_to, p, e1, steps),
            point_lock(f"{name}.p_e2", body, relative_to, p, e2, steps),
            point_lock(f"{name}.axis_e1", body, relative_to, q, e1, steps),
            point_lock(f"{name}.axis_e2", body, relative_to, q, e2, steps),
            point_lock(f"{name}.twist_e2", body, relative_to, r, e2, steps)]


def point_on_line(name: str, body: str, relative_to: str | None, point, axis, steps=()) -> list[Load]:
    """``point`` of ``body`` stays on the line through it along ``axis`` (2 locks); all
    rotations and the translation along the line stay free."""
    e1, e2 = perpendicular_pair(axis)
    return [point_lock(f"{name}.e1", body, relative_to, point, e1, steps),
            point_lock(f"{name}.e2", body, relative_to, point, e2, steps)]


def joint_rows(model, name: str) -> list[int]:
    """Indices into ``model.loads`` of the locks of joint ``name``."""
    idx = [i for i, ld in enumerate(model.loads) if ld.name.startswith(name + ".")]
    if not idx:
        raise KeyError(f"model {model.name!r}: no joint locks named {name}.*")
    return idx


def joint_reaction(compiled, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Current reaction of joint ``name`` on its ``body``: force (3,) [N] and moment (3,) [N mm]
    about the first lock's point, model frame, from the last increment's constraint impulses.

    Directions of locks relative to a moving body are taken at its current orientation."""
    from .loads import _rot_world
    m = compiled.model
    ld = compiled.loads
    st = compiled.state
    F = np.zeros(3)
    M = np.zeros(3)
    rows = joint_rows(m, name)
    bi = compiled.body_index[m.loads[rows[0]].body]
    R = st.Rp[bi] @ compiled.bodies.Q[bi].T
    x0 = st.c[bi] + R @ (np.asarray(m.loads[rows[0]].point, float) - compiled.bodies.com[bi])
    for i in rows:
        f = float(ld.force[i])
        if not np.isfinite(f):
            continue
        r_ = int(ld.rel[i])
        n = _rot_world(st.Rp, compiled.bodies.Q, r_, ld.axis[i])
        x = st.c[bi] + R @ (np.asarray(m.loads[i].point, float) - compiled.bodies.com[bi])
        F += f * n
        M += np.cross(x - x0, f * n)
    return F, M
