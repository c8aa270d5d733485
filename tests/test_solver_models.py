"""Hand-made test models for the solver tests (helpers, no tests; no other engineer's code needed)."""
from __future__ import annotations

import numpy as np

from kneeprep.model.model import Endpoint, Model, RigidBody, Spring, Step, TriSurface


def ground(name="ground", com=(0.0, 0.0, 0.0)):
    return RigidBody(name=name, mass=0.0, com=np.array(com, float), inertia=np.zeros((3, 3)), fixed=True)


def ball(name="ball", mass=1e-3, com=(0.0, 0.0, 0.0), inertia=(1.0, 1.0, 1.0)):
    return RigidBody(name=name, mass=mass, com=np.array(com, float), inertia=np.diag(inertia).astype(float))


def oscillator(k=10.0, m=1e-3, stretch=2.0, length=50.0, duration=0.1, interval=0.001, law="linear",
               damping=0.0, e_l=0.03):
    """Body on a spring along x from a ground point; released from rest with the
    spring stretched by ``stretch`` mm (rest length = length - stretch)."""
    g = ground()
    b = ball(mass=m, com=(length, 0.0, 0.0))
    sp = Spring(name="s", structure="test", law=law, a=Endpoint("ground", np.zeros(3)),
                b=Endpoint("ball", np.array([length, 0.0, 0.0])), stiffness=k,
                slack_length=length - stretch, linear_strain=e_l, damping=0.0, tension_only=False)
    return Model(name="osc", bodies=[g, b], springs=[sp],
                 steps=[Step("free", duration, damping=damping, output_interval=interval)])


def icosphere(radius, subdiv=4, center=(0.0, 0.0, 0.0)):
    import trimesh
    m = trimesh.creation.icosphere(subdiv, radius=radius)
    return TriSurface(np.asarray(m.vertices) + np.asarray(center, float), np.asarray(m.faces, np.int64))


def slab(lx=80.0, ly=80.0, lz=10.0, top=0.0):
    """Closed box surface, top face at z = top."""
    import trimesh
    m = trimesh.creation.box(extents=(lx, ly, lz))
    m.apply_translation((0, 0, top - lz / 2))
    m = m.subdivide().subdivide()
    return TriSurface(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))
