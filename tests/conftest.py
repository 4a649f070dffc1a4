import os
from pathlib import Path

# Imported before pytest's faulthandler plugin arms (conftests load before pytest_configure):
# pyceres' import installs glog's fatal-signal handler, and a handler installed after
# faulthandler's would replace it. In this order a native crash prints every thread's
# Python stack (checked with an os.abort() test; glog's native trace did not follow there).
import pyceres  # noqa: F401
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_KITTI = Path(os.environ.get("MONOPAIR_KITTI", REPO.parent / "shared" / "kitti"))


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """The real KITTI labels + calibs (no images); tests using it skip when it is absent."""
    if not (SHARED_KITTI / "training" / "label_2").is_dir():
        pytest.skip(f"real KITTI labels not found at {SHARED_KITTI} (set MONOPAIR_KITTI)")
    return SHARED_KITTI
