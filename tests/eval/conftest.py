"""A small suite run shared by the suite and report tests (test_small scene, 2 samples, 3 methods)."""

from __future__ import annotations

from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parent / "data"


def oracle_suite(counter: Path, **metrics) -> dict:
    """A suite dict: an oracle command that returns the ground truth in the camera frame, the same
    with an off-by-a-shift method (deliberately wrong), and a command that always fails."""
    env = {"COUNTER": str(counter)}
    return {
        "name": "oracle", "scene": "test_small", "teeth": [26], "views": [1], "seeds": [0],
        "individuals": 2,
        "metrics": {"align": False, "n_samples": 2000, **metrics},
        "methods": [
            {"name": "gt", "command": "{python} gt_method.py {sample} {camera} {out}",
             "oracle_files": ["tooth.ply"], "env": env, "timeout_s": 60},
            {"name": "broken", "command": "{python} gt_method.py {sample} {camera} {out} --fail",
             "env": env, "timeout_s": 60},
        ],
    }


@pytest.fixture(scope="session")
def suite_data(tmp_path_factory) -> Path:
    """A dataset folder the suite tests share (rendered once)."""
    return tmp_path_factory.mktemp("suite_data")


@pytest.fixture(scope="session")
def oracle_run(tmp_path_factory, suite_data):
    """(SuiteResult, counter file) of the oracle suite, without the report."""
    from eval.suite import run_suite
    from eval.suite_config import suite_from_dict

    root = tmp_path_factory.mktemp("oracle_run")
    counter = root / "calls.txt"
    suite = suite_from_dict(oracle_suite(counter))
    result = run_suite(suite, root / "run", base=DATA, data_dir=suite_data, report=False,
                       progress=False)
    return result, counter
