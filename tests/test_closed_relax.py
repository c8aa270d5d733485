"""Tests of kneeprep.geometry.closed_relax: the articular / deep faces of a closed plate target
cut out by the morph's labels and laid out again like an open sheet (``closed_plate_relax``)."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_rimline import _template_plate  # noqa: E402


def test_bad_faces_value_is_refused():
    from kneeprep.geometry.closed_relax import setup_closed_plate
    with pytest.raises(ValueError, match="faces must be"):
        setup_closed_plate(object(), np.zeros((0, 4), int), np.zeros(0, int), {}, faces="top")


@pytest.mark.slow
def test_closed_relax_on_the_template_plate():
    """On a closed target that is the template's own shape (flat articular and deep faces,
    a height field over their plane), both faces are laid out again (not skipped), no quad of
    the plane layouts folds, no node falls outside them, every node ends on the target, and
    the morph meets every issue-3 target there, as the sliding fit does."""
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.geometry.morph import morph_template
    from kneeprep.model.model import TriSurface
    t, v, f = _template_plate()
    res = morph_template(t, TriSurface(v, f), None,
                         MeshParams(frame="opensim", closed_plate_relax="both"))
    r = res.report
    cr = r["closed_plate_relax"]
    assert set(cr) == {"top", "bottom"}
    for key in ("top", "bottom"):
        assert "skipped" not in cr[key], cr[key]
        assert cr[key]["n_folded"] == 0 and cr[key]["n_outside"] == 0
        assert cr[key]["tilt_deg"] < 85.0
    assert r["quality"]["n_inverted"] == 0
    assert r["all_checks_pass"], r["checks"]
    # the template's layout is reproduced: top rim nodes placed round the whole rim curve
    assert r["distance_mm"]["mesh_to_target"]["max"] <= 0.5


@pytest.mark.slow
def test_closed_relax_refused_keeps_the_sliding(monkeypatch):
    """A part that fails the height-field test (here: fold_tilt set to 1 deg, below the
    template plate's own tilt) is not laid out: the report says why, and the mesh is exactly
    the one of the sliding fit (closed_plate_relax off): both faces' old rims and parts are
    restored."""
    from kneeprep.geometry import morph
    from kneeprep.geometry.mesh_params import MeshParams
    from kneeprep.model.model import TriSurface
    t, v, f = _template_plate()
    off = morph.morph_template(t, TriSurface(v, f), None, MeshParams(frame="opensim"))
    monkeypatch.setattr(morph, "CLOSED_RELAX_FOLD_TILT", 1.0)
    res = morph.morph_template(t, TriSurface(v, f), None,
                               MeshParams(frame="opensim", closed_plate_relax="both"))
    cr = res.report["closed_plate_relax"]
    for key in ("top", "bottom"):
        assert "not a height field" in cr[key].get("skipped", ""), cr[key]
        assert cr[key]["tilt_deg"] > 1.0
    np.testing.assert_array_equal(res.nodes, off.nodes)
