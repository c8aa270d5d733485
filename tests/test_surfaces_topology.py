"""Digital topology of masks (simple points, Euler characteristic, homotopic tunnel filling
and handle cutting) and the surface stage's topology repair (SurfaceParams.topology_repair)."""
import numpy as np
import pytest

from kneeprep.geometry import mask_topology as T
from kneeprep.geometry import surfaces as S
from kneeprep.geometry.label_topology import plan_plugs, surface_genus_components
from kneeprep.geometry.params import SurfaceParams

SPACING = (0.5, 0.6, 0.7)


def _ring(n=12, hole=4, h=3):
    """Square ring (solid torus): outer n-4 voxels, square hole of side ``hole``."""
    m = np.zeros((n, n, h + 2), bool)
    m[2:n - 2, 2:n - 2, 1:h + 1] = True
    c = n // 2
    m[c - hole // 2:c - hole // 2 + hole, c - hole // 2:c - hole // 2 + hole, 1:h + 1] = False
    return m


def test_simple_points():
    line = np.zeros((7, 7, 7), bool)
    line[1:6, 3, 3] = True
    assert T.is_simple(line, (1, 3, 3))          # end of a line: removal keeps one component
    assert not T.is_simple(line, (3, 3, 3))      # middle: removal splits it
    cube = np.zeros((7, 7, 7), bool)
    cube[1:6, 1:6, 1:6] = True
    assert not T.is_simple(cube, (3, 3, 3))      # interior: removal makes a cavity
    assert T.is_simple(cube, (1, 3, 3))          # face voxel
    assert T.is_simple(cube, (1, 1, 1))          # corner voxel
    # a voxel whose 18-neighbourhood background would be split (closes a tunnel when added)
    ring = _ring(8, 2, 1)                        # 1 voxel thick ring, 2x2 hole
    hole = (3, 3, 1)
    assert not ring[hole]
    pinhole = np.zeros((7, 7, 3), bool)
    pinhole[1:6, 1:6, 1] = True
    pinhole[3, 3, 1] = False                     # one voxel missing in a one-voxel sheet
    assert not T.is_simple(pinhole, (3, 3, 1))   # adding it closes the tunnel
    with pytest.raises(ValueError, match="border"):
        T.is_simple(line, (0, 3, 3))


def test_euler_characteristic_analytic():
    one = np.zeros((3, 3, 3), bool)
    one[1, 1, 1] = True
    assert T.euler_characteristic(one) == 1 and T.euler_characteristic(one, False) == 1
    assert T.euler_characteristic(_ring()) == 0 and T.euler_characteristic(_ring(), False) == 0
    shell = np.zeros((10, 10, 10), bool)
    shell[1:9, 1:9, 1:9] = True
    shell[4:6, 4:6, 4:6] = False                 # a cavity: chi = 1 + 1
    assert T.euler_characteristic(shell) == 2 and T.euler_characteristic(shell, False) == 2
    diag = np.zeros((4, 4, 4), bool)
    diag[1, 1, 1] = diag[2, 2, 2] = True         # touching at a corner only
    assert T.euler_characteristic(diag) == 1      # one 26-component
    assert T.euler_characteristic(diag, False) == 2  # two 6-components
    plate = np.zeros((14, 8, 3), bool)
    plate[1:13, 1:7, 1] = True
    plate[3, 3, 1] = plate[9, 4, 1] = False      # two pinholes: genus 2
    assert T.mask_genus(plate) == 2 and T.mask_genus(plate, False) == 2
    # a diagonal pair of missing voxels: one tunnel for (6, 26) (the background is connected
    # through the shared edge), two cubes' edge keeps the foreground closed for (26, 6)
    crack = np.zeros((8, 8, 3), bool)
    crack[1:7, 1:7, 1] = True
    crack[3, 3, 1] = crack[4, 4, 1] = False
    assert T.mask_genus(crack, False) == 1 and T.mask_genus(crack, True) == 2


@pytest.mark.parametrize("fg26", [True, False])
def test_fill_tunnels_ring_and_plate(fg26):
    ring = _ring(12, 4, 3)
    f = T.fill_tunnels(ring, fg26=fg26)
    assert np.all(f[ring])                       # a superset
    assert T.euler_characteristic(f, fg26) == 1  # genus 0, one component
    assert (f & ~ring).sum() == 16               # one 4 x 4 membrane, one voxel thick
    plate = np.zeros((16, 10, 4), bool)
    plate[1:15, 1:9, 1:3] = True                 # two voxels thick
    plate[4:6, 4:6, 1:3] = False                 # a 2 x 2 tunnel
    plate[10, 5, 1:3] = False                    # a pinhole
    f = T.fill_tunnels(plate, SPACING, fg26=fg26)
    assert T.euler_characteristic(f, fg26) == 1
    assert (f & ~plate).sum() == 4 + 1           # one layer per tunnel


def test_cut_handles_ring():
    ring = _ring(12, 4, 3)
    c = T.cut_handles(ring)
    assert not np.any(c & ~ring)                 # a subset
    assert T.euler_characteristic(c) == 1
    assert (ring & ~c).sum() == 2 * 3            # one cross-section of the 2 x 3 wall


def test_mask_topology_bad_input():
    with pytest.raises(ValueError, match="boolean"):
        T.fill_tunnels(np.zeros((4, 4, 4), np.uint8))
    with pytest.raises(ValueError, match="empty"):
        T.cut_handles(np.zeros((4, 4, 4), bool))


def test_plan_plugs_budget():
    plate = np.zeros((24, 12, 4), bool)
    plate[1:23, 1:11, 1:3] = True
    plate[4:8, 4:8, 1:3] = False                 # 4 x 4 tunnel: plug of 16
    plate[15, 5, 1:3] = False                    # pinholes: plugs of 1
    plate[19, 7, 1:3] = False
    add, sa, sl = plan_plugs(plate, SPACING, 1e9)
    assert sa == [1, 1, 16] and sl == []
    add, sa, sl = plan_plugs(plate, SPACING, 10)
    assert sa == [1, 1] and sl == [16] and add.sum() == 2
    assert not np.any(add & plate)


def _image(mask):
    """Label image of ``mask`` (ITK index order) on a rotated anisotropic grid."""
    import SimpleITK as sitk
    from scipy.spatial.transform import Rotation

    img = sitk.GetImageFromArray(mask.astype(np.uint8).transpose(2, 1, 0))
    img.SetSpacing(SPACING)
    img.SetOrigin((10.0, -20.0, 30.0))
    img.SetDirection(tuple(Rotation.from_euler("xyz", [20, -35, 50], degrees=True)
                           .as_matrix().ravel()))
    return img


def _thin_sheet():
    """A one-voxel-thick 40 x 30 sheet (20 x 21 x 0.6 mm) with 3 pinholes and a 2-voxel slit."""
    m = np.zeros((48, 38, 9), bool)
    m[4:44, 4:34, 4] = True
    for i, j in ((12, 10), (30, 12), (20, 25)):
        m[i, j, 4] = False
    m[36, 26, 4] = m[37, 26, 4] = False
    return m


def test_surface_topology_repair_sheet():
    """The pinholes and the slit of a one-voxel sheet are tunnels of the extracted surface;
    fill_tunnels makes it genus 0 by adding the missing voxels (1 per pinhole, 2 for the
    slit), and the surface stays within the distance targets of the voxel boundary."""
    img = _image(_thin_sheet())
    surf0, info0 = S._label_to_surface(img, 1, SurfaceParams(), "sheet")
    assert surface_genus_components(surf0.faces) == (4, 1)
    assert T.mask_genus(_thin_sheet(), fg26=False) == 4
    assert "topology" not in info0
    p = SurfaceParams(topology_repair="fill_tunnels")
    surf, info = S._label_to_surface(img, 1, p, "sheet")
    t = info["topology"]
    assert t["changed"] and t["genus_before"] == 4 and t["genus_after"] == 0
    assert surface_genus_components(surf.faces) == (0, 1)
    assert t["plugs_added"] == [1, 1, 1, 2] and t["plugs_left"] == []
    nvox = 40 * 30 - 5
    assert t["voxels_added"] == 5 and t["added_fraction"] == pytest.approx(5 / nvox)
    assert t["volume_added_mm3"] == pytest.approx(5 * np.prod(SPACING))
    assert info["n_voxels_meshed"] == nvox + 5
    rep = S.surface_report(surf, img, 1)
    assert rep["euler_characteristic"] == 2 and rep["watertight"]
    assert rep["distance_mean_mm"] <= 0.25 and rep["distance_p95_mm"] <= 1.0
    # the enclosed volume is the repaired binary's: the label's plus about the plugs' voxels
    assert rep["relative_volume_change"] == pytest.approx(5 / nvox, abs=0.01)
    # a budget below one plug leaves every tunnel (reported), surface unchanged
    p = SurfaceParams(topology_repair="fill_tunnels", topology_max_added_fraction=0.5 / nvox)
    with pytest.warns(RuntimeWarning, match="'sheet'.*genus 4 kept"):
        surf2, info2 = S._label_to_surface(img, 1, p, "sheet")
    assert not info2["topology"]["changed"] and info2["topology"]["plugs_left"] == [2, 1, 1, 1]
    np.testing.assert_array_equal(surf2.vertices, surf0.vertices)


def test_surface_topology_repair_leaves_genus_zero_alone():
    """A ball has genus 0: the repair does nothing and the surface is the one without it."""
    n = 30
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1) - (n - 1) / 2
    ball = np.linalg.norm(idx * np.array(SPACING), axis=-1) <= 5.0
    img = _image(ball)
    s0 = S.label_to_surface(img, 1, SurfaceParams())
    s1, info = S._label_to_surface(img, 1, SurfaceParams(topology_repair="fill_tunnels"), None)
    assert info["topology"] == {"method": "fill_tunnels", "genus_before": 0,
                                "components_before": 1, "changed": False, "genus_after": 0,
                                "components_after": 1}
    np.testing.assert_array_equal(s1.vertices, s0.vertices)
    np.testing.assert_array_equal(s1.faces, s0.faces)


def test_plugs_avoid_other_labels():
    """A 2 x 2 hole through a two-voxel cartilage sheet filled by the bone label below it (the
    bone pokes through to the joint side): by default the plug caps the hole on the joint side
    with background voxels; with topology_plugs_avoid_labels off it takes the bone voxels."""
    lab = np.zeros((30, 26, 14), np.uint8)
    lab[3:27, 3:23, 2:6] = 2                     # bone
    lab[5:25, 5:21, 6:8] = 1                     # cartilage sheet on it, two voxels thick
    lab[14:16, 12:14, 6:8] = 2                   # the bone through the sheet
    img = _image(lab)
    out = {}
    for avoid in (True, False):
        p = SurfaceParams(topology_repair="fill_tunnels", topology_plugs_avoid_labels=avoid,
                          topology_max_added_fraction=0.1)
        surf, info = S._label_to_surface(img, 1, p, "cartilage")
        t = info["topology"]
        assert t["changed"] and t["genus_before"] == 1 and t["genus_after"] == 0
        out[avoid] = t
    assert out[False]["voxels_added"] == 4 and out[False]["voxels_added_from_other_labels"] == 4
    assert out[True]["voxels_added_from_other_labels"] == 0
    # the cap lies on the sheet's joint side (z = 8) over the hole and the sheet around it
    sub = lab == 1
    add, _, _ = plan_plugs(sub, SPACING, 1e9, avoid=(lab != 0) & ~sub)
    assert add.sum() == out[True]["voxels_added"] == 16  # 4 x 4: the hole and its rim
    assert np.all(np.argwhere(add)[:, 2] == 8)
    assert T.mask_genus(sub | add, fg26=False) == 0


@pytest.mark.slow
def test_real_knee_medial_tibial_cartilage_repaired():
    """The shipped pyMSKT label map's medial tibial cartilage has two tunnels (surface genus
    2); the repair closes them with 5 voxels, and the surface keeps the issue's distance
    targets against the label's own voxel boundary and its volume within 0.1 %."""
    import SimpleITK as sitk
    from pathlib import Path

    img = sitk.ReadImage(str(Path(__file__).parent / "data" / "surfaces"
                             / "SAG_3D_DESS_RIGHT_bones_cart_men_fib-label.nrrd"))
    s0 = S.label_to_surface(img, 2, SurfaceParams())
    assert surface_genus_components(s0.faces) == (2, 1)
    surf, info = S._label_to_surface(img, 2, SurfaceParams(topology_repair="fill_tunnels"),
                                     "medial_tibial_cartilage")
    t = info["topology"]
    assert t["changed"] and (t["genus_before"], t["genus_after"]) == (2, 0)
    assert surface_genus_components(surf.faces) == (0, 1)
    assert info["n_voxels_meshed"] == info["n_voxels"] + t["voxels_added"]
    assert t["volume_added_mm3"] == pytest.approx(t["voxels_added"] * np.prod(img.GetSpacing()))
    rep = S.surface_report(surf, img, 2)
    assert rep["distance_mean_mm"] <= 0.25 and rep["distance_p95_mm"] <= 1.0
    assert abs(rep["relative_volume_change"]) < 0.001


def test_surface_topology_repair_partial_budget_warns():
    """A budget of 3.5 voxels takes the three pinholes' plugs and leaves the slit's (2 voxels):
    genus 4 -> 1, with a warning naming the structure and the plug left."""
    img = _image(_thin_sheet())
    nvox = 40 * 30 - 5
    p = SurfaceParams(topology_repair="fill_tunnels", topology_max_added_fraction=3.5 / nvox)
    with pytest.warns(RuntimeWarning, match="'sheet'.*genus 4 -> 1: 1 tunnel plug"):
        surf, info = S._label_to_surface(img, 1, p, "sheet")
    t = info["topology"]
    assert t["changed"] and t["plugs_added"] == [1, 1, 1] and t["plugs_left"] == [2]
    assert surface_genus_components(surf.faces) == (1, 1) and t["genus_after"] == 1


def test_plan_plugs_keeps_pieces_apart():
    """Two separate rings: each gets its own 4 x 4 membrane and nothing joins them."""
    a = _ring(12, 4, 3)
    two = np.concatenate([a, np.zeros((3,) + a.shape[1:], bool), a], axis=0)
    add, sa, sl = plan_plugs(two, SPACING, 1e9)
    assert sa == [16, 16] and sl == []
    from scipy import ndimage

    assert ndimage.label(two | add, structure=np.ones((3, 3, 3)))[1] == 2


@pytest.mark.parametrize("hole", [4, 12])
def test_fill_tunnels_band_start_matches_box(hole):
    """Starting the thinning from the 4 mm band around the mask (a ball when the hole is
    narrower than 8 mm) or from the whole box (the band is a solid torus around a 12 mm hole:
    fallback) gives the same membrane."""
    ring = _ring(hole + 10, hole, 3)
    a = T.fill_tunnels(ring, (1.0, 1.0, 1.0), fg26=False, band_mm=4.0)
    b = T.fill_tunnels(ring, (1.0, 1.0, 1.0), fg26=False, band_mm=None)
    np.testing.assert_array_equal(a, b)
    assert (a & ~ring).sum() == hole * hole and T.mask_genus(a, fg26=False) == 0
    band = np.pad(ring, 1)
    from scipy import ndimage

    band = ndimage.distance_transform_edt(~band) <= 4.0
    band[[0, -1]] = False
    band[:, [0, -1]] = False
    band[:, :, [0, -1]] = False
    assert T._is_ball(band, False) == (hole < 8)
