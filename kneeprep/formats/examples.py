"""Small canonical Models that exercise every entity kind of the Model contract.

Used by the format tests, the documentation examples and anyone who needs a
deck to try a tool on.  Numbers are plausible, not anatomical.
"""
from __future__ import annotations

import numpy as np

from kneeprep.model import model as M

#: Small-strain meniscus constants (REFERENCE.md, "Menisci"): MPa, axis 3 circumferential
MENISCUS_CONSTANTS = dict(E1=27.5, E2=27.5, E3=125.0, nu12=0.33, nu13=0.1, nu23=0.1,
                          G12=12.5, G13=2.0, G23=2.0, c=1.0)


def hex_block(nx: int, ny: int, nz: int, size=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)):
    """A structured hex8 block.

    Returns
    -------
    nodes : (n, 3) float64 mm, node index ``i + (nx+1) * (j + (ny+1) * k)``
    elements : (m, 8) int64, Abaqus C3D8 order (bottom face CCW seen from +z, then top)
    """
    xs = np.linspace(0, size[0], nx + 1) + origin[0]
    ys = np.linspace(0, size[1], ny + 1) + origin[1]
    zs = np.linspace(0, size[2], nz + 1) + origin[2]
    Z, Y, X = np.meshgrid(zs, ys, xs, indexing="ij")
    nodes = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])

    def nid(i, j, k):
        return i + (nx + 1) * (j + (ny + 1) * k)

    els = []
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                els.append([nid(i, j, k), nid(i + 1, j, k), nid(i + 1, j + 1, k), nid(i, j + 1, k),
                            nid(i, j, k + 1), nid(i + 1, j, k + 1), nid(i + 1, j + 1, k + 1), nid(i, j + 1, k + 1)])
    return nodes, np.asarray(els, dtype=np.int64)


def _tetra(center, r):
    c = np.asarray(center, float)
    v = c + r * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    # outward CCW faces
    f = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], dtype=np.int64)
    return M.TriSurface(vertices=v, faces=f)


def tiny_model() -> M.Model:
    """A model with every entity kind: 3 rigid bodies (one fixed), 3 materials,
    one 2-element hex body with sets and a surface, a Blankevoort and a linear
    spring, three contact pairs (linear, exponential, tabular), an amplitude,
    one load of each kind, two steps, a frame and meta data."""
    femur = M.RigidBody(name="femur", mass=0.0005, com=np.array([0.0, 0.0, 40.0]),
                        inertia=np.diag([0.3, 0.3, 0.1]),
                        surfaces={"bone": _tetra([0, 0, 40], 10.0), "cartilage": _tetra([0, 0, 31], 3.0)},
                        fixed=True)
    af = np.eye(4)
    af[:3, 3] = [0.0, 0.0, -10.0]
    tibia = M.RigidBody(name="tibia", mass=0.0004, com=np.array([0.0, 0.0, -10.0]),
                        inertia=np.diag([0.2, 0.2, 0.05]),
                        surfaces={"bone": _tetra([0, 0, -10], 8.0), "cartilage": _tetra([0, 0, 0], 3.0)},
                        anatomical_frame=af)
    patella = M.RigidBody(name="patella", mass=0.00002, com=np.array([0.0, 30.0, 30.0]),
                          inertia=np.diag([0.001, 0.001, 0.001]))
    mats = [M.Material(name="bone", kind="rigid", density=1.9e-9),
            M.Material(name="meniscus", kind="orthotropic_fung", density=1.5e-9, params=dict(MENISCUS_CONSTANTS)),
            M.Material(name="soft", kind="linear_elastic", density=1.0e-9, params=dict(E=10.0, nu=0.3))]
    nodes, els = hex_block(2, 1, 1, size=(4.0, 2.0, 2.0), origin=(10.0, -1.0, 2.0))
    axes = np.repeat(np.eye(3)[None], len(els), axis=0)
    hb = M.HexBody(name="medial_meniscus", nodes=nodes, elements=els, material="meniscus", element_axes=axes,
                   node_sets={"bottom": np.array([0, 1, 2, 3, 4, 5], dtype=np.int64),
                              "top": np.array([6, 7, 8, 9, 10, 11], dtype=np.int64)},
                   element_sets={"all": np.array([0, 1], dtype=np.int64)},
                   surfaces={"top_face": np.array([[0, 1], [1, 1]], dtype=np.int64)})
    springs = [
        M.Spring(name="ACLam_1", structure="ACLam", law="blankevoort",
                 a=M.Endpoint(body="femur", point=np.array([2.0, 5.0, 30.0])),
                 b=M.Endpoint(body="tibia", point=np.array([-2.0, 8.0, 0.0])),
                 stiffness=5000.0, slack_length=29.0, linear_strain=0.03, damping=0.003),
        M.Spring(name="mm_horn_1", structure="medial_meniscus_anterior_horn", law="linear",
                 a=M.Endpoint(body="medial_meniscus", point=nodes[0].copy(), node=0),
                 b=M.Endpoint(body="tibia", point=np.array([10.0, -1.0, -10.0])),
                 stiffness=120.0, slack_length=12.0, tension_only=False, estimated=True),
    ]
    contacts = [
        M.ContactPair(name="tf_medial", master=("tibia", "cartilage"), slave=("femur", "cartilage"),
                      law="linear", params={"stiffness": 50.0}, friction=0.01),
        M.ContactPair(name="mm_tibia", master=("tibia", "cartilage"), slave=("medial_meniscus", "bottom"),
                      law="exponential", params={"p0": 10.0, "c0": 0.1}),
        M.ContactPair(name="pf", master=("femur", "bone"), slave=("patella", "bone"), law="tabular",
                      table=np.array([[-0.1, 0.0], [0.0, 0.5], [0.5, 10.0]]), friction=0.0),
    ]
    # patella has no surface "bone": give it one so references resolve
    patella.surfaces["bone"] = _tetra([0, 30, 30], 4.0)
    amps = [M.Amplitude(name="ramp", time=np.array([0.0, 0.1, 0.3]), value=np.array([0.0, 0.0, 1.0]))]
    loads = [
        M.Load(name="ap_force", kind="force", body="tibia", vector=np.array([0.0, 1.0, 0.0]),
               point=np.array([0.0, 0.0, -300.0]), magnitude=80.0, amplitude="ramp", steps=["load"]),
        M.Load(name="ie_torque", kind="torque", body="tibia", vector=np.array([0.0, 0.0, 1.0]),
               magnitude=8000.0, amplitude="ramp", frame="tibia", steps=["load"]),
        M.Load(name="flexion", kind="prescribed_rotation", body="tibia", relative_to="femur",
               axis=np.array([1.0, 0.0, 0.0]), point=np.array([0.0, 0.0, 20.0]),
               magnitude=0.5, amplitude="ramp"),
        M.Load(name="quadriceps", kind="actuator", body="patella", relative_to="femur",
               point=np.array([0.0, 32.0, 34.0]), point_b=np.array([0.0, 20.0, 150.0]),
               magnitude=5.0, amplitude="ramp"),
    ]
    steps = [M.Step(name="settle", duration=0.1, damping=50.0, output_interval=0.01),
             M.Step(name="load", duration=0.2, damping=10.0, output_interval=0.02, target_dt=1e-6)]
    frames = {"ct_from_mr": np.eye(4), "landmarks_from_ct": np.diag([-1.0, -1.0, 1.0, 1.0])}
    return M.Model(name="tiny", bodies=[femur, tibia, patella], hex_bodies=[hb], materials=mats,
                   springs=springs, contacts=contacts, amplitudes=amps, loads=loads, steps=steps,
                   gravity=np.array([0.0, 0.0, -9810.0]), frames=frames,
                   meta={"side": "right", "note": "canonical test model"})
