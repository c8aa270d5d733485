"""Ligament law, bundle construction, library, atlas mapping; OpenSim and SIMM cross-checks."""
import numpy as np
import pytest

from kneeprep.errors import KneeprepError
from kneeprep.model.ligaments import (blankevoort_damping, blankevoort_force, distribute_fibers, linear_limit_strain,
                                      make_bundles, spring_strain, transition_strain)

STRAINS = np.concatenate([np.linspace(-0.05, 0.2, 251), [0.0, 1e-6, 0.0599999, 0.06, 0.0600001]])


def _opensim_forces(strains, k, e_t, L0=0.05, c=0.0, rates=None):
    """Tension of OpenSim's Blankevoort1991Ligament between ground and a slider body (metres)."""
    osim = pytest.importorskip("opensim")
    m = osim.Model()
    body = osim.Body("b", 1.0, osim.Vec3(0), osim.Inertia(1))
    m.addBody(body)
    j = osim.SliderJoint("j", m.getGround(), body)
    m.addJoint(j)
    lig = osim.Blankevoort1991Ligament("lig", m.getGround(), osim.Vec3(0), body, osim.Vec3(0))
    lig.set_linear_stiffness(k)
    lig.set_slack_length(L0)
    lig.set_transition_strain(e_t)
    lig.set_damping_coefficient(c)
    m.addForce(lig)
    s = m.initSystem()
    q = j.getCoordinate()
    out_e, out_f = [], []
    rates = np.zeros(len(strains)) if rates is None else rates
    for e, r in zip(strains, rates):
        q.setValue(s, L0 * (1.0 + e))
        q.setSpeedValue(s, L0 * r)
        m.realizeVelocity(s)
        out_e.append(lig.getStrain(s))
        out_f.append(lig.getTotalForce(s))
    return np.array(out_e), np.array(out_f)


@pytest.mark.parametrize("k,e_l", [(820.0, 0.03), (3000.0, 0.02), (150.0, 0.05)])
def test_blankevoort_matches_opensim(k, e_l):
    e_t = transition_strain(e_l)  # OpenSim's transition strain is 2 e_l
    assert linear_limit_strain(e_t) == e_l
    eps, f_os = _opensim_forces(STRAINS, k, e_t)
    f = blankevoort_force(eps, k, e_l)  # evaluated at OpenSim's own strain value
    scale = np.maximum(np.abs(f_os), 1e-300)
    rel = np.abs(f - f_os) / scale
    nz = f_os != 0
    assert np.all(rel[nz] <= 1e-9), rel[nz].max()
    assert np.all(f[~nz] == 0.0)
    assert nz.sum() > 150  # the comparison covers toe and linear regions


def test_trap_transition_strain_not_linear_limit():
    # passing e_l where OpenSim wants e_t gives a different curve: the mapping matters
    eps, f_os = _opensim_forces(np.array([0.04, 0.1]), 820.0, 0.03)
    f_wrong = blankevoort_force(eps, 820.0, 0.03)
    assert np.all(np.abs(f_wrong - f_os) / f_os > 0.1)


def test_damping_matches_opensim_above_phase_out():
    k, e_l, c_d = 820.0, 0.03, 0.003 / 820.0  # OpenSim damping_coefficient c = c_d k
    strains = np.array([0.02, 0.05, 0.08, 0.15])
    rates = np.array([0.5, 1.0, 2.0, 0.1])
    eps, f_os = _opensim_forces(strains, k, 2 * e_l, c=c_d * k, rates=rates)
    f = blankevoort_force(eps, k, e_l) + blankevoort_damping(eps, rates, k, c_d)
    np.testing.assert_allclose(f, f_os, rtol=1e-9)
    # no damping while shortening
    assert blankevoort_damping(0.05, -1.0, k, c_d) == 0.0


def test_blankevoort_analytic_points():
    assert blankevoort_force(0.06, 1000.0, 0.03) == pytest.approx(30.0)   # k e^2/(4 e_l) = k (e - e_l) at 2 e_l
    assert blankevoort_force(0.1, 1000.0, 0.03) == pytest.approx(70.0)
    assert blankevoort_force(-0.01, 1000.0, 0.03) == 0.0
    with pytest.raises(KneeprepError):
        blankevoort_force(0.1, 1.0, 0.0)


def test_make_bundles_reference_strain_and_errors():
    pa = np.array([[0, 0, 0], [1, 0, 0]], float)
    pb = np.array([[0, 30, 0], [1, 33, 0]], float)
    s = make_bundles("ACLam", "femur", pa, "tibia", pb, stiffness=820.0, reference_strain=0.05)
    assert [x.name for x in s] == ["ACLam1", "ACLam2"]
    assert s[0].slack_length == pytest.approx(30 / 1.05)
    assert spring_strain(s[1]) == pytest.approx(0.05)
    # zero-length ligament
    with pytest.raises(KneeprepError, match="length"):
        make_bundles("LCL", "femur", pa, "tibia", pa, stiffness=600.0, reference_strain=0.0)
    with pytest.raises(KneeprepError, match="exactly one"):
        make_bundles("LCL", "femur", pa, "tibia", pb, stiffness=600.0)
    with pytest.raises(KneeprepError, match="stiffness"):
        make_bundles("LCL", "femur", pa, "tibia", pb, stiffness=-1.0, slack_length=30.0)


def test_reference_pose_changes_slack_length():
    T = np.eye(4)
    T[1, 3] = 10.0  # tibia 10 mm higher in the reference pose
    s = make_bundles("PT", "patella", [0, 0, 0], "tibia", [0, -40, 0], stiffness=3000.0, reference_strain=0.0,
                     reference_poses={"tibia": T})
    assert s[0].slack_length == pytest.approx(30.0)
    assert spring_strain(s[0], {"tibia": T}) == pytest.approx(0.0)


def test_distribute_fibers_over_regions():
    A = np.array([[0, 0, 0], [10, 0, 0]], float)
    B = np.array([[10, 20, 0], [0, 20, 0]], float)  # given in the opposite order
    pa, pb = distribute_fibers(A, B, 4)
    np.testing.assert_allclose(pa[:, 0], [1.25, 3.75, 6.25, 8.75])
    np.testing.assert_allclose(pb[:, 0], pa[:, 0])  # ordered consistently: fibers parallel
    pa1, pb1 = distribute_fibers([[1, 2, 3]], B, 3)
    assert np.all(pa1 == [1, 2, 3])


# -- lenhart2015 ----------------------------------------------------------------
@pytest.fixture(scope="module")
def lenhart():
    from kneeprep.model.assemble import LENHART2015_DIR, build_lenhart2015_model
    from kneeprep.model.library import read_ligament_table
    model = build_lenhart2015_model()
    table = {r.bundle: r for r in read_ligament_table(LENHART2015_DIR / "ligaments" / "ligaments_lenhart2015.csv")}
    return model, table


def test_lenhart2015_reference_strains_match_simm(lenhart):
    model, table = lenhart
    assert len(model.springs) == len(table) == 75
    unwrapped, wrapped = {}, {}
    for s in model.springs:
        r = table[s.name]
        diff = spring_strain(s) - r.reference_strain
        (wrapped if r.wrap_objects else unwrapped)[s.name] = diff
    assert len(unwrapped) == 45 and len(wrapped) == 30
    bad = {n: d for n, d in unwrapped.items() if abs(d) > 0.002}
    # the only exception is lPFL4, whose slack length in lenhart2015.osim is lPFL5's value
    # (0.0329245 m, a copy in the source data): the SIMM strain -0.12 cannot hold with it.
    assert set(bad) == {"lPFL4"}, bad
    assert table["lPFL4"].slack_length == pytest.approx(table["lPFL5"].slack_length, abs=1e-9)
    # wrapped bundles: straight springs are shorter than the wrapped path (never longer)
    assert max(wrapped.values()) <= 0.002


def test_lenhart2015_structures_and_params(lenhart):
    model, _ = lenhart
    by = {}
    for s in model.springs:
        by.setdefault(s.structure, []).append(s)
        assert s.law == "blankevoort" and s.linear_strain == 0.03 and not s.estimated
    assert len(by["ACLam"]) == 6 and len(by["LPFL"]) == 8 and len(by["PCAPm"]) == 4 and len(by["PCAPl"]) == 4
    assert all(s.stiffness == 820.0 for s in by["ACLam"])
    assert all(s.a.body == "patella" and s.b.body == "tibia" for s in by["PT"])


def test_atlas_mapping_recovers_attachments():
    """Atlas attachments transferred onto a moved copy of the atlas bones land where the
    known rigid motion puts them, and the springs are marked estimated."""
    from scipy.spatial.transform import Rotation

    from kneeprep.model.assemble import build_model, lenhart2015_surfaces
    from kneeprep.model.library import atlas_bundles_for, read_ligament_table
    from kneeprep.model.model import TriSurface
    from kneeprep.model.params import LigamentsParams
    surfs = lenhart2015_surfaces()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [8, -12, 15], degrees=True).as_matrix()
    T[:3, 3] = [20.0, -15.0, 7.0]
    moved = {k: TriSurface(v.vertices @ T[:3, :3].T + T[:3, 3], v.faces) for k, v in surfs.items()}
    lig = LigamentsParams(structures=["ACLam", "LCL", "PT"])
    model, report = build_model(moved, ligaments=lig)
    table = read_ligament_table()
    for s in model.springs:
        assert s.estimated
    rows = {r.bundle: r for st in ("ACLam", "LCL", "PT") for r in atlas_bundles_for(st, table)}
    err = [np.linalg.norm(s.a.point - (T[:3, :3] @ rows[s.name].point_a + T[:3, 3])) for s in model.springs]
    assert max(err) < 0.5, max(err)
    # strains in the reference pose equal the atlas reference strains
    for s in model.springs:
        assert spring_strain(s) == pytest.approx(rows[s.name].reference_strain, abs=1e-9)
    assert all(r["estimated"] for r in report["springs"])


def test_atlas_slack_lengths_use_the_atlas_reference_pose():
    """A specimen imaged at 20 deg flexion: the estimated bundles keep the atlas slack lengths
    (their reference strains hold in the atlas's extended reference pose), so their strain at the
    imaged pose differs from the reference strain, as it should."""
    from scipy.spatial.transform import Rotation

    from kneeprep.model.assemble import build_model, lenhart2015_surfaces
    from kneeprep.model.library import atlas_bundles_for, read_ligament_table
    from kneeprep.model.model import TriSurface
    from kneeprep.model.params import LigamentsParams
    surfs = lenhart2015_surfaces()
    R = Rotation.from_rotvec(np.radians(20.0) * np.array([0, 0, -1.0])).as_matrix()  # flex the tibia 20 deg
    moved = {k: (TriSurface(v.vertices @ R.T, v.faces) if k in ("tibia", "fibula", "medial_tibial_cartilage",
                                                               "lateral_tibial_cartilage") else v)
             for k, v in surfs.items()}
    structures = ["ACLam", "PCLal", "LCL"]
    model, _ = build_model(moved, ligaments=LigamentsParams(structures=structures))
    table = read_ligament_table()
    rows = {r.bundle: r for st in structures for r in atlas_bundles_for(st, table)}
    for s in model.springs:
        L_atlas = np.linalg.norm(rows[s.name].point_b - rows[s.name].point_a)
        assert s.slack_length == pytest.approx(L_atlas / (1 + rows[s.name].reference_strain), rel=1e-6)
    flexed = [spring_strain(s) - rows[s.name].reference_strain for s in model.springs]
    assert max(np.abs(flexed)) > 0.02  # at the imaged (flexed) pose the strains have changed
    model2, _ = build_model(moved, ligaments=LigamentsParams(structures=structures, atlas_reference_pose=False))
    for s in model2.springs:  # the naive alternative: reference strains imposed at the imaged pose
        assert spring_strain(s) == pytest.approx(rows[s.name].reference_strain, abs=1e-9)


# --- atlas mapping onto bones cropped by the field of view -------------------------------------
_SCAN = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # anatomical -> LPS (supine knee)


def _rigid(angles_deg, shift):
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix() @ _SCAN
    T[:3, 3] = shift
    return T


def _voxel_surface(vertices, faces, pitch=0.7, z_min=-np.inf):
    """The surface a segmentation would give: the solid voxelised on an axis-aligned grid, the
    voxels below z_min removed (an image field of view), meshed by kneeprep.geometry.surfaces."""
    import SimpleITK as sitk
    import trimesh

    from kneeprep.geometry.surfaces import label_to_surface
    vg = trimesh.Trimesh(vertices, faces).voxelized(pitch).fill()
    a = vg.matrix.astype(np.uint8)
    origin = vg.transform[:3, 3]
    a[:, :, origin[2] + pitch * np.arange(a.shape[2]) < z_min] = 0
    img = sitk.GetImageFromArray(np.ascontiguousarray(a.transpose(2, 1, 0)))
    img.SetSpacing((pitch,) * 3)
    img.SetOrigin(tuple(float(x) for x in origin))
    return label_to_surface(img, 1)


def _tibial_attachments():
    from kneeprep.model.library import read_ligament_table
    return np.array([r.point_b if r.body_b == "tibia" else r.point_a for r in read_ligament_table()
                     if "tibia" in (r.body_a, r.body_b)])


def test_atlas_onto_itself_is_exact():
    """Mapping the atlas onto a rigidly moved copy of itself returns the moved attachments to
    1e-6 mm (the closest points become the moved vertices themselves)."""
    from kneeprep.model.library import AtlasRegistration, lenhart2015_atlas_bones
    from kneeprep.model.model import TriSurface
    bones = lenhart2015_atlas_bones()
    T = _rigid([8, -12, 15], [-70.0, -5.0, 10.0])
    moved = {b: TriSurface(s.vertices @ T[:3, :3].T + T[:3, 3], s.faces) for b, s in bones.items()}
    reg = AtlasRegistration(moved, "right", atlas_surfaces=bones)
    pts = _tibial_attachments()
    Tt, rms = reg("tibia")
    assert rms < 1e-6
    err = np.linalg.norm(pts @ Tt[:3, :3].T + Tt[:3, 3] - (pts @ T[:3, :3].T + T[:3, 3]), axis=1)
    assert err.max() < 1e-6, err.max()


def test_crop_caps_found_only_on_cut_bones():
    from kneeprep.model.library import crop_caps, lenhart2015_atlas_bones
    bones = lenhart2015_atlas_bones()
    tib = bones["tibia"]
    caps = crop_caps(tib)            # the atlas tibia itself ends in a cut shaft (y = -103.8 mm)
    v = tib.vertices
    assert caps.any() and np.all(v[caps, 1] < v[:, 1].min() + 2.0 + 1e-9)
    assert not crop_caps(bones["patella"]).any() and not crop_caps(bones["femur"]).any()


def test_atlas_mapping_onto_a_tibia_cropped_by_the_field_of_view():
    """The sample-knee failure: a tibia cut 43 mm below its top by the image field of view
    (segmented, with a flat lid) against the 87 mm atlas tibia.  Matching all points (the old
    ICP) lays the atlas sideways (attachments ~40 mm off); with the crop caps excluded the
    tibial attachments land within 1.5 mm of where the known motion puts them (voxels 0.7 mm)."""
    from kneeprep.model.library import AtlasRegistration, lenhart2015_atlas_bones
    bones = lenhart2015_atlas_bones()
    T = _rigid([8, -12, 15], [-70.0, -5.0, 10.0])
    tib = bones["tibia"]
    spec = _voxel_surface(tib.vertices @ T[:3, :3].T + T[:3, 3], tib.faces, z_min=-48.0)
    assert np.ptp(spec.vertices[:, 2]) < 45.0          # really cropped (the atlas tibia is 87 mm long)
    reg = AtlasRegistration({"tibia": spec}, "right", atlas_surfaces=bones)
    Tt, rms = reg("tibia")
    pts = _tibial_attachments()
    err = np.linalg.norm(pts @ Tt[:3, :3].T + Tt[:3, 3] - (pts @ T[:3, :3].T + T[:3, 3]), axis=1)
    assert err.max() < 1.5, err.max()
    assert reg.info["tibia"]["specimen_cap_vertices"] > 0
