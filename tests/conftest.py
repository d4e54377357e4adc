"""Shared fixtures: the `../shared/data` folder beside the checkout, skipped with a reason when absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = Path(os.environ.get("TOOTHBENCH_SHARED", REPO.parent / "shared")) / "data"


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"needs {path} (the shared data beside the checkout; set TOOTHBENCH_SHARED to "
                    "the folder that holds data/ to use another location)")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """`../shared/data`, or skip."""
    return _require(SHARED_DATA)


@pytest.fixture(scope="session")
def sjtu_ssm_dir() -> Path:
    """The real-population SSM folder (`sjtu-teeth/ssm`), or skip."""
    return _require(SHARED_DATA / "sjtu-teeth" / "ssm")


@pytest.fixture(scope="session")
def sjtu_crowns_dir() -> Path:
    """One real patient's crowns (`sjtu-teeth/crowns/patient0`), or skip."""
    return _require(SHARED_DATA / "sjtu-teeth" / "crowns" / "patient0")


@pytest.fixture(scope="session")
def vtp_scan() -> Path:
    """The labelled upper-jaw scan `mesh-labeler/Example_01.vtp`, or skip."""
    return _require(SHARED_DATA / "mesh-labeler" / "Example_01.vtp")
