"""Tests of kneeprep.geometry.repair: genus of closed surfaces and the tunnel repair of closed
plate targets, on solids whose topology and volumes are known exactly (manifold3d booleans)."""
import sys
from pathlib import Path

import numpy as np
import pytest

from kneeprep.errors import MeshError
from kneeprep.geometry.repair import close_plate_tunnels, surface_genus

sys.path.insert(0, str(Path(__file__).parent))
from test_rimline import _template_plate  # noqa: E402

m3 = pytest.importorskip("manifold3d")
trimesh = pytest.importorskip("trimesh")


def _arrays(man, R=None, t=(0.0, 0.0, 0.0)):
    mesh = man.to_mesh()
    v = np.asarray(mesh.vert_properties, float)[:, :3]
    f = np.asarray(mesh.tri_verts, np.int64)
    if R is not None:
        v = v @ R.T + np.asarray(t)
    return v, f


def _rotation():
    from scipy.spatial.transform import Rotation
    return Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()


def test_genus_of_known_surfaces():
    s = trimesh.creation.icosphere(3)
    assert surface_genus(s.vertices, s.faces) == 0
    t = trimesh.creation.torus(10.0, 3.0)
    assert surface_genus(t.vertices, t.faces) == 1
    # two disjoint tori: genus 2 (summed over the pieces)
    v2 = np.vstack([t.vertices, t.vertices + [40.0, 0, 0]])
    f2 = np.vstack([t.faces, t.faces + len(t.vertices)])
    assert surface_genus(v2, f2) == 2
    # a plate with two through-holes: genus 2
    box = m3.Manifold.cube((30, 20, 2), center=True)
    c = m3.Manifold.cylinder(4, 2.0, 2.0, 32, center=True)
    v, f = _arrays(box - c.translate((-7, 0, 0)) - c.translate((7, 0, 0)))
    assert surface_genus(v, f) == 2


def test_genus_counts_a_pinch_vertex_once_per_fan():
    """Two tetrahedra sharing one vertex: two spheres pinched together (genus 0), where the
    plain Euler formula with 7 vertices would say otherwise."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1],
                  [-1, 0, 0], [0, -1, 0], [0, 0, -1]], float)
    tet = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    f = np.vstack([tet, np.array([[0, 5, 4], [0, 4, 6], [0, 6, 5], [4, 5, 6]])])
    assert surface_genus(v, f) == 0


def test_genus_refuses_an_open_surface():
    s = trimesh.creation.icosphere(2)
    with pytest.raises(MeshError, match="not shared by exactly two faces"):
        surface_genus(s.vertices, s.faces[1:])


def test_genus_zero_target_is_left_alone():
    v, f = _arrays(m3.Manifold.cube((30, 20, 2), center=True))
    assert close_plate_tunnels(v, f) is None


def test_cylindrical_tunnel_is_plugged_at_the_plate_levels():
    """A 30 x 20 x 2 mm plate with a cylindrical tunnel (radius 3 mm, 64-gon) through its
    thickness, in a generic frame.  The repair must give genus 0, keep every original vertex
    on the surface, put the plug's top at the plate's top level minus the inset (the plate is
    flat: the harmonic extension of its heights is exact), and add the polygon's area x
    (thickness - 2 inset), up to the dip of the plug within one voxel of the tunnel wall."""
    from kneeprep.geometry.morph import Surface
    T, r, N, inset, h = 2.0, 3.0, 64, 0.05, 0.3
    R = _rotation(); t0 = np.array([100.0, -50.0, 30.0])
    plate = m3.Manifold.cube((30, 20, T), center=True) - m3.Manifold.cylinder(T + 2, r, r, N,
                                                                              center=True)
    v, f = _arrays(plate, R, t0)
    assert surface_genus(v, f) == 1
    rep = close_plate_tunnels(v, f, voxel=h, inset=inset)
    i = rep.info
    assert i["genus_before"] == 1 and i["genus_after"] == 0 and i["tunnels_closed"] == 1
    assert surface_genus(rep.vertices, rep.faces) == 0
    a_poly = N / 2 * r * r * np.sin(2 * np.pi / N)
    # footprint = grid columns inside the hole: within one column row of the perimeter
    assert abs(i["tunnel_footprint_area_mm2"][0] - a_poly) < h * 2 * np.pi * r
    expect = a_poly * (T - 2 * inset)
    assert expect * 0.99 < i["volume_added_mm3"] <= expect * (1 + 1e-9)
    assert i["volume_before_mm3"] == pytest.approx(plate.volume(), rel=1e-9)
    # every original vertex is still on the surface (the union keeps the original triangles)
    d = Surface(rep.vertices, rep.faces).closest(v, exact=True)[1]
    assert d.max() < 1e-9
    # the plug's top and bottom over the tunnel: at +-(T/2 - inset) (the plug is decimated
    # in float32 in the plate frame: 1e-5 mm)
    loc = (rep.vertices - t0) @ R
    cen = loc[rep.faces].mean(1)
    inner = np.linalg.norm(cen[:, :2], axis=1) < r - h
    assert inner.sum() >= 2
    z = np.abs(loc[rep.faces[inner]][..., 2])
    # at most 1e-5 above that level; below it by no more than the plug's dive at one voxel
    # inside the margin (0.3 T h / margin, margin 1 mm)
    assert z.max() <= T / 2 - inset + 1e-5 and z.min() >= T / 2 - inset - 0.3 * T * h / 1.0
    # the mm frame is kept: outside the tunnel nothing moved
    far = np.linalg.norm(loc[:, :2], axis=1) > r + 1.5
    assert far.sum() >= 8 and np.allclose(np.abs(loc[far, 2]), T / 2, atol=1e-9)


def test_small_tunnels_below_min_area_are_left():
    T = 2.0
    plate = (m3.Manifold.cube((30, 20, T), center=True)
             - m3.Manifold.cylinder(T + 2, 3.0, 3.0, 48, center=True).translate((-7, 0, 0))
             - m3.Manifold.cylinder(T + 2, 0.6, 0.6, 16, center=True).translate((8, 0, 0)))
    v, f = _arrays(plate)
    rep = close_plate_tunnels(v, f, min_area=2.0)
    i = rep.info
    assert i["genus_before"] == 2 and i["tunnels_closed"] == 1 and i["genus_after"] == 1
    assert len(i["tunnels_left_footprint_mm2"]) == 1
    assert i["tunnels_left_footprint_mm2"][0] < 2.0


def test_handle_not_through_the_thickness():
    """A plate with a handle standing on it (a vertical ring half sunk into the plate): genus 1,
    but no tunnel runs through the plate's thickness.  strict -> MeshError naming the target;
    otherwise the surface comes back unchanged with genus 1 left."""
    T = 2.0
    ring = (m3.Manifold.cylinder(2.0, 5.0, 5.0, 48, center=True)
            - m3.Manifold.cylinder(3.0, 3.5, 3.5, 48, center=True)).rotate((90, 0, 0))
    solid = m3.Manifold.cube((30, 20, T), center=True) + ring.translate((0, 0, T / 2 + 2.0))
    v, f = _arrays(solid)
    assert surface_genus(v, f) == 1
    with pytest.raises(MeshError, match="my_plate: .*genus 1 .*genus 1 is left"):
        close_plate_tunnels(v, f, name="my_plate", strict=True)
    rep = close_plate_tunnels(v, f, strict=False)
    assert rep.info["tunnels_closed"] == 0 and rep.info["genus_after"] == 1
    assert len(rep.faces) == len(f)


def test_open_target_is_refused():
    s = trimesh.creation.icosphere(2)
    with pytest.raises(MeshError, match="bad_plate: cannot repair"):
        close_plate_tunnels(s.vertices, s.faces[2:], name="bad_plate")


def _template_plate_with_tunnel(radius=2.5):
    """The medial tibial template's own boundary as a closed target, with a vertical
    cylindrical tunnel (thickness axis y) cut through its middle."""
    t, v, f = _template_plate()
    plate = m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(v),
                                  tri_verts=np.ascontiguousarray(f, np.uint64)))
    cyl = m3.Manifold.cylinder(40.0, radius, radius, 48, center=True).rotate((90, 0, 0))
    c = v.mean(0)
    out = (plate - cyl.translate(tuple(c))).to_mesh64()
    return (np.asarray(out.vert_properties, float)[:, :3], np.asarray(out.tri_verts, np.int64))


@pytest.mark.slow
def test_morph_on_a_plate_target_with_a_tunnel():
    """morph_template with close_tunnels on a template-shaped plate with a 5 mm tunnel: the
    target is repaired (genus 1 -> 0, warned, in the report with its figures against the
    original surface) and the mesh follows the repaired target without an inverted element.
    Without the repair the same target leaves 5 targets unmet (min SJ 0.24, AR 16.7, max
    distance 2.0 mm, volume +2.7 %), docs/meshing.md."""
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.morph import morph_template
    from kneeprep.geometry.templates import load_template
    from kneeprep.model.model import TriSurface
    v, f = _template_plate_with_tunnel()
    assert surface_genus(v, f) == 1
    p = MeshParams(frame="opensim", close_tunnels=True)
    res = morph_template(load_template("medial_tibial_cartilage"), TriSurface(v, f), None, p)
    r = res.report
    tr = r["target_repair"]
    assert tr["genus_before"] == 1 and tr["genus_after"] == 0 and tr["tunnels_closed"] == 1
    assert any("closed 1 tunnel" in w for w in r["warnings"])
    assert r["quality"]["n_inverted"] == 0
    # the plug holds the tunnel's volume (pi r^2 x ~2.5 mm thick plate)
    assert 0.6 * np.pi * 2.5 ** 2 * 2.5 < tr["volume_added_mm3"] < np.pi * 2.5 ** 2 * 3.0
    assert 0 < tr["fraction_samples_on_plugs"] < 0.1
    # where the target is real, the mesh is on it; over the plug it is off the original
    assert tr["mesh_to_original_real"]["mean"] <= 0.1
    assert tr["mesh_to_original"]["max"] > 1.0
    assert r["distance_mm"]["mesh_to_target"]["mean"] <= 0.1
    assert tr["volume_error_original"] == pytest.approx(
        r["volume_mesh_mm3"] / tr["volume_before_mm3"] - 1)
    assert tr["volume_after_mm3"] == pytest.approx(r["volume_target_mm3"])
    # the repaired target is the template's own shape (but for the plug's 0.05 mm inset), so
    # the morph meets every issue-3 target on it (aligned on the original surface: with the
    # plug's vertices in the ICP it settled at scale 0.89, volume -4.0 %)
    assert abs(r["volume_error"]) <= 0.02 and r["all_checks_pass"], r["checks"]


DATA = __import__("pathlib").Path(__file__).resolve().parent / "data" / "meshing"


@pytest.mark.slow
@pytest.mark.parametrize("ds", ["pymskt", "sample_knee"])
def test_label_map_patellar_cartilage_with_tunnels(ds, tmp_path):
    """The label-map patellar cartilages (pyMSKT: genus 4; sample knee copy: genus 6) meshed
    with close_tunnels: the tunnels with a footprint >= tunnel_min_area are plugged (3 on
    each), the rest is left and said; the report's volumes and areas agree with the surfaces;
    no inverted element."""
    import json

    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.mesh_stage import _read_stl, run_mesh
    s = "patellar_cartilage"
    with pytest.warns(UserWarning, match="tunnel"):
        # one morph: the restarts (S13-R) are not what this test is about
        res = run_mesh(DATA / ds, [s], MeshParams(frame="LPS", close_tunnels=True, restarts=0),
                       tmp_path / "m")
    rep = json.loads((tmp_path / "m" / "mesh_quality.json").read_text())["structures"][s]
    tr = rep["target_repair"]
    tgt = _read_stl(DATA / ds / f"{s}.stl")
    g0 = surface_genus(tgt.vertices, tgt.faces)
    assert tr["genus_before"] == g0 == {"pymskt": 4, "sample_knee": 6}[ds]
    assert tr["tunnels_closed"] == 3
    assert all(a >= 2.0 for a in tr["tunnel_footprint_area_mm2"])
    assert 0 <= tr["genus_after"] < g0
    assert any("genus" in w and "closed 3 tunnel" in w for w in rep["warnings"])
    v = tgt.vertices; f = tgt.faces
    vol0 = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    assert tr["volume_before_mm3"] == pytest.approx(abs(vol0), rel=1e-9)
    assert tr["volume_after_mm3"] == pytest.approx(rep["volume_target_mm3"], rel=1e-12)
    assert 0 < tr["volume_added_mm3"] < 0.15 * tr["volume_before_mm3"]
    assert tr["area_after_mm2"] > tr["area_before_mm2"]
    # where the target is real the mesh lies on it as closely as on the repaired target
    assert tr["mesh_to_original_real"]["mean"] <= 0.1
    assert rep["quality"]["n_inverted"] == 0
    assert res["summary"][s]["n_inverted"] == 0


def test_strict_counts_the_small_tunnels_left_on_purpose():
    """strict raises only for handles beyond the small tunnels left under min_area: a plate
    with a 3 mm tunnel, a 0.6 mm one and a handle standing on it has genus 3; after the repair
    genus 2 is left, one more than the small tunnel."""
    T = 2.0
    ring = (m3.Manifold.cylinder(2.0, 5.0, 5.0, 48, center=True)
            - m3.Manifold.cylinder(3.0, 3.5, 3.5, 48, center=True)).rotate((90, 0, 0))
    plate = (m3.Manifold.cube((40, 20, T), center=True)
             - m3.Manifold.cylinder(T + 2, 3.0, 3.0, 48, center=True).translate((-12, 0, 0))
             - m3.Manifold.cylinder(T + 2, 0.6, 0.6, 16, center=True).translate((12, 0, 0)))
    v, f = _arrays(plate + ring.translate((0, 0, T / 2 + 2.0)))
    assert surface_genus(v, f) == 3
    with pytest.raises(MeshError, match="genus 2 is left \\(1 tunnel"):
        close_plate_tunnels(v, f, min_area=2.0, strict=True)
    rep = close_plate_tunnels(v, f, min_area=2.0, strict=False)
    assert rep.info["tunnels_closed"] == 1 and rep.info["genus_after"] == 2


def test_volume_split_of_a_plugged_box():
    """volume_split on exactly known solids in a generic frame: original = a 30 x 20 x 3 mm
    box with a cylindrical tunnel (r 3 mm) through its thickness, repaired = the box, 'mesh' =
    the box with a 2 mm strip cut off one end: plug = pi r^2 3, all of it in the mesh; the
    mesh misses the strip (2 x 20 x 3 mm^3), all of it in the 3 mm rim band; nothing extra."""
    from kneeprep.geometry.morph import Surface
    from kneeprep.geometry.repair import TunnelRepair, volume_split
    R, t = _rotation(), (5.0, -3.0, 12.0)
    box = m3.Manifold.cube((30.0, 20.0, 3.0), center=True)
    cyl = m3.Manifold.cylinder(10.0, 3.0, 3.0, 128, center=True)
    ov, of = _arrays(box - cyl.translate((4.0, 1.0, 0.0)), R, t)
    bv, bf = _arrays(box, R, t)
    mv, mf = _arrays(m3.Manifold.cube((28.0, 20.0, 3.0), center=True).translate((1.0, 0, 0)), R, t)
    rep = TunnelRepair(bv, bf, {}, original=Surface(ov, of))
    s = volume_split(mv, mf, rep, voxel=0.1, rim_band=3.0)
    plug = np.pi * 9.0 * 3.0 * (128 / (2 * np.pi)) * np.sin(2 * np.pi / 128)  # 128-gon
    assert s["plug"] == pytest.approx(plug, rel=0.03)
    assert s["plug_in_mesh"] == pytest.approx(s["plug"], abs=0.5)
    assert s["missed_plug"] < 0.5
    assert s["repaired"] == pytest.approx(1800.0, rel=0.01)
    assert s["missed"] == pytest.approx(120.0, rel=0.03)
    assert s["missed_rim"] == pytest.approx(s["missed"], abs=0.5)
    assert s["extra"] < 0.5
    with pytest.raises(ValueError):
        volume_split(mv, mf, rep, voxel=0.0)


def test_bay_of_the_outline_is_filled():
    """bay_width: a 30 x 20 x 3 mm plate (generic frame, genus 0) with a notch 3 mm wide and
    6 mm deep cut in from one long edge is repaired with bay_width 5 mm: one bay of footprint
    ~18 mm^2 filled, the volume added between 0.8 and 1 x the notch's 54 mm^3 (the plug keeps
    its inset and dives where it meets the notch's walls, but stands full height at the
    mouth), genus 0, the original vertices away from the notch kept; a narrower bay_width
    (2 mm) leaves the target alone (None), as does bay_width 0."""
    from kneeprep.geometry.morph import Surface
    R, t = _rotation(), (5.0, -3.0, 12.0)
    plate = m3.Manifold.cube((30.0, 20.0, 3.0), center=True)
    notch = m3.Manifold.cube((3.0, 6.0, 10.0), center=True).translate((2.0, -7.0, 0.0))
    v, f = _arrays(plate - notch, R, t)
    assert surface_genus(v, f) == 0
    assert close_plate_tunnels(v, f, voxel=0.2) is None
    assert close_plate_tunnels(v, f, voxel=0.2, bay_width=2.0) is None
    rep = close_plate_tunnels(v, f, voxel=0.2, bay_width=5.0)
    i = rep.info
    assert i["bays_closed"] == 1 and i["tunnels_closed"] == 0 and i["genus_after"] == 0
    assert i["bay_area_mm2"][0] == pytest.approx(18.0, rel=0.1)
    assert 0.8 * 54.0 < i["volume_added_mm3"] < 54.0
    # original vertices farther than 3 mm from the notch are on the repaired surface
    nc = np.array([2.0, -7.0, 0.0]) @ R.T + t
    far = np.linalg.norm(v - nc, axis=1) > 3.0 + 5.0
    d = Surface(rep.vertices, rep.faces).closest(v[far], exact=True)[1]
    assert d.max() < 1e-9
