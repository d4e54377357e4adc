"""Reading a dataset from Python (synth.core.reader): the arrays against the files and independent
readers, the README's example run as written."""

from __future__ import annotations

import os
import re
import shutil

import cv2
import numpy as np
import pytest

from synth import Dataset
from synth.core.dataset import read_manifest
from synth.core.errors import InputError

from ..conftest import REPO


def test_samples_decode_lazily_with_the_documented_dtypes_and_layout(tiny_dataset):
    data = Dataset(tiny_dataset)
    assert len(data) == 3 and data.ids == [r["id"] for r in read_manifest(tiny_dataset)]
    sample = data["000001"]
    assert sample.id == data[1].id and data[-1].id == "000002"
    h, w = sample.camera.height, sample.camera.width
    assert sample.image.shape == (h, w, 3) and sample.image.dtype == np.uint8
    assert sample.mask.dtype == bool and sample.highlight.dtype == bool and sample.labels.dtype == np.uint16
    assert sample.depth.shape == (h, w) and sample.depth.dtype == np.float32
    # against OpenCV's own reading of the files: RGB from BGR, normals x, y, z from z, y, x
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    raw = cv2.imread(str(sample.folder / "normals.exr"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(sample.normals, raw[..., ::-1])
    assert np.array_equal(sample.image, cv2.imread(str(sample.folder / "image.png"))[..., ::-1])
    # the normals face the camera (negative z) where the tooth is, and are unit length
    n = sample.normals[sample.mask]
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-3) and (n[:, 2] < 0).mean() > 0.95
    assert sample.labels[sample.mask].min() == sample.tooth_fdi
    assert sample.image is sample.image  # decoded once
    assert sample.verify() == [] and data.verify().ok


def test_a_missing_file_is_named_and_a_folder_that_is_no_dataset_refused(tiny_dataset, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(tiny_dataset, copy)
    sample = Dataset(copy)[0]
    (sample.folder / "depth.exr").write_bytes(b"changed")
    assert any("depth.exr changed" in p for p in sample.verify())
    with pytest.raises(InputError, match="not a dataset"):
        Dataset(tmp_path)
    with pytest.raises(KeyError):
        Dataset(copy)["nope"]


def test_the_readmes_example_runs(tiny_dataset):
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("## Reading a dataset in Python", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    exec(compile(code.replace('"data26"', repr(str(tiny_dataset))), "README", "exec"), {})
