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
