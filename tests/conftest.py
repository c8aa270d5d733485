import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_images"


def pytest_collection_modifyitems(config, items):
    if shutil.which("ccx") is None:
        skip = pytest.mark.skip(reason="CalculiX (ccx) not on PATH")
        for item in items:
            if "ccx" in item.keywords:
                item.add_marker(skip)


@pytest.fixture
def root() -> Path:
    return ROOT


@pytest.fixture(scope="module")
def plate_sheet():
    """(template, sheet, bone): the medial tibial plate template, its articular face as an open
    sheet and its deep face as the bone (a 2.5 mm plate, no rim sliver: nothing is trimmed)."""
    import numpy as np

    from kneeprep.geometry.templates import face_nodes, load_template
    from kneeprep.model.model import TriSurface
    t = load_template("medial_tibial_cartilage")
    qa = face_nodes(t.elements, t.surfaces["articular"])
    qd = face_nodes(t.elements, t.surfaces["deep"])
    fa = np.concatenate([qa[:, [0, 1, 2]], qa[:, [0, 2, 3]]])
    fd = np.concatenate([qd[:, [0, 1, 2]], qd[:, [0, 2, 3]]])
    used, inv = np.unique(fd, return_inverse=True)
    return t, TriSurface(t.nodes, fa), TriSurface(t.nodes[used], inv.reshape(-1, 3))
