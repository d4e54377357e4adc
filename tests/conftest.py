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


@pytest.fixture(scope="session")
def tiny_scene():
    """test_small at 128x72 and 2 spp: a real rendered dataset in about a second per sample."""
    from synth.scene_config import load_scene, scene_from_dict

    data = load_scene("test_small").model_dump(mode="json")
    data["name"] = "tiny"
    data["render"].update(scale=0.1, spp=2, diffuse_spp=2)
    return scene_from_dict(data, source="tiny scene")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, tiny_scene) -> Path:
    """A real 3-sample dataset of `tiny_scene` (seed 3). Read only: copy it before changing it."""
    from synth.generation import generate

    root = tmp_path_factory.mktemp("tiny") / "ds"
    generate(tiny_scene, root, n=3, seed=3, scene_file="tiny")
    return root


@pytest.fixture(scope="session")
def sjtu_photos_dir() -> Path:
    """Real photographs of the patient whose crowns are `sjtu_crowns_dir`, with their boundary lines
    and reference 7's saved fit (`sjtu-teeth/photos/patient0`), or skip."""
    return _require(SHARED_DATA / "sjtu-teeth" / "photos" / "patient0")
