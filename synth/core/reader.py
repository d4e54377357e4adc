"""Reading a dataset from Python: `Dataset` (a folder of the dataset layout) and its `Sample`s.

    from synth import Dataset

    data = Dataset("data26")
    sample = data[0]                      # or data["000000"]; `for sample in data: ...`
    sample.image, sample.mask, sample.depth, sample.camera, sample.tooth

Every attribute is decoded on first use and kept. Arrays, by file:

- image, diffuse: (H, W, 3) uint8, RGB (8-bit sRGB as stored);
- highlight, mask: (H, W) bool;
- labels: (H, W) uint16 (0 background, 1 gingiva, else the tooth's FDI number);
- depth: (H, W) float32, camera-frame z in mm (not ray length), 0 where no surface;
- normals: (H, W, 3) float32, camera-frame unit normals in x, y, z order (OpenCV axes: x right,
  y down, z forward). `cv2.imread` of the EXR itself returns the channels as z, y, x and needs
  ``OPENCV_IO_ENABLE_OPENEXR=1`` set before cv2 is imported; this reader does both for you;
- camera: `synth.core.camera.Camera`; tooth: `trimesh.Trimesh` (local tooth frame, mm);
  scene: the sample's scene.json as a dict; record: its manifest line.

A sample of real photographs (`synth.photos`) has no diffuse, highlight, depth or normals: asking
for one raises `InputError` naming the file; `Sample.files` lists what a sample has.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from synth.core.camera import Camera
from synth.core.dataset import (DATASET_JSON, SampleFile, VerifyReport, _check_sample, dataset_sample_files,
                                decode, read_manifest, verify)
from synth.core.errors import InputError

__all__ = ["Dataset", "Sample"]


class Sample:
    """One sample folder of a dataset; attributes are decoded lazily (module docstring).

    Attributes
    ----------
    id : str
    folder : Path
    record : dict
        Its manifest line (tooth, view, seed, files and their sha256, ...).
    """

    def __init__(self, folder: Path, record: dict[str, Any]):
        self.folder = Path(folder)
        self.record = dict(record)
        self.id = str(record["id"])

    def __repr__(self) -> str:
        return f"Sample({self.id!r}, tooth={self.record.get('tooth')}, view={self.record.get('view')})"

    @property
    def files(self) -> tuple[str, ...]:
        """The file names this sample holds (its manifest record's)."""
        return tuple(self.record.get("files", {}))

    @property
    def tooth_fdi(self) -> int:
        return int(self.record["tooth"])

    def _read(self, name: SampleFile) -> Any:
        if str(name) not in self.record.get("files", {}):
            raise InputError(f"sample {self.id} has no {name} (it holds {', '.join(self.files)}); a "
                             "real photograph has no diffuse, highlight, depth or normals")
        return decode(self.folder / name)

    @cached_property
    def image(self) -> np.ndarray:
        return self._read(SampleFile.IMAGE)

    @cached_property
    def diffuse(self) -> np.ndarray:
        return self._read(SampleFile.DIFFUSE)

    @cached_property
    def highlight(self) -> np.ndarray:
        return self._read(SampleFile.HIGHLIGHT) > 0

    @cached_property
    def mask(self) -> np.ndarray:
        return self._read(SampleFile.MASK) > 0

    @cached_property
    def labels(self) -> np.ndarray:
        return self._read(SampleFile.LABELS)

    @cached_property
    def depth(self) -> np.ndarray:
        return self._read(SampleFile.DEPTH)

    @cached_property
    def normals(self) -> np.ndarray:
        return self._read(SampleFile.NORMALS)

    @cached_property
    def camera(self) -> Camera:
        if str(SampleFile.CAMERA) not in self.record.get("files", {}):
            raise InputError(f"sample {self.id} has no camera.json")
        return Camera.load(self.folder / SampleFile.CAMERA)

    @cached_property
    def tooth(self):
        return self._read(SampleFile.TOOTH)

    @cached_property
    def scene(self) -> dict[str, Any]:
        return self._read(SampleFile.SCENE)

    def verify(self) -> list[str]:
        """What is wrong with this sample's files against its manifest record (empty: all match)."""
        return _check_sample(self.folder, self.record, ())


class Dataset:
    """A dataset folder (README, "Datasets"): its samples in manifest order.

    Parameters
    ----------
    root : path
        The folder holding dataset.json, manifest.jsonl and samples/.

    Raises
    ------
    InputError
        If `root` holds no dataset.json or its manifest is damaged.
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not (self.root / DATASET_JSON).is_file():
            raise InputError(f"{self.root} is not a dataset (no {DATASET_JSON}); make one with "
                             "'toothbench generate' or 'toothbench photo import'")
        self._records = read_manifest(self.root)
        self._index = {r["id"]: i for i, r in enumerate(self._records)}

    @cached_property
    def info(self) -> dict[str, Any]:
        """dataset.json: the resolved scene (or the photo import's sources), versions, seed."""
        return decode(self.root / DATASET_JSON)

    @property
    def sample_files(self) -> tuple[str, ...]:
        """The files every sample holds (all of a render's; fewer for real photographs)."""
        return dataset_sample_files(self.info)

    @property
    def ids(self) -> list[str]:
        return [r["id"] for r in self._records]

    def __len__(self) -> int:
        return len(self._records)

    def __getitem__(self, key: int | str) -> Sample:
        if isinstance(key, str):
            if key not in self._index:
                raise KeyError(f"{self.root} has no sample {key!r}")
            key = self._index[key]
        record = self._records[key]  # IndexError past the end, negative indices count back
        return Sample(self.root / "samples" / record["id"], record)

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, {len(self)} samples)"

    def verify(self) -> VerifyReport:
        """`synth.core.dataset.verify` of the whole folder (reads every byte)."""
        return verify(self.root)
