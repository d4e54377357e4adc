"""Dataset I/O: atomic sample folders, `manifest.jsonl`, `dataset.json`, resume and verification.

Layout (DESIGN.md, "A dataset"):

    DATASET/
      dataset.json      resolved scene config, tool versions, seed
      manifest.jsonl    one line per COMPLETE sample: {"id", "seed", ..., "files": {name: sha256}}
      samples/<id>/     image.png, diffuse.png, highlight.png, mask.png, labels.png, depth.exr,
                        normals.exr, camera.json, tooth.ply, scene.json

A sample is written into `samples/.<id>.partial/`, renamed into place in one `os.replace`, and only
then appended to the manifest (one line, flushed and fsynced). So after an interruption a sample is
either in the manifest and complete, or not in the manifest: `open_for_resume` removes any folder or
torn last manifest line the interruption left, and the run continues from there.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from synth.errors import InputError

__all__ = ["SAMPLE_FILES", "json_default", "encode", "decode", "DatasetWriter", "read_manifest", "VerifyReport", "verify"]

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # read when OpenCV first codes an EXR
import cv2  # noqa: E402

SAMPLE_FILES: tuple[str, ...] = ("image.png", "diffuse.png", "highlight.png", "mask.png", "labels.png",
                                 "depth.exr", "normals.exr", "camera.json", "tooth.ply", "scene.json")
MANIFEST = "manifest.jsonl"
DATASET_JSON = "dataset.json"


def json_default(value: Any) -> Any:
    """`json.dumps` default: numpy arrays and scalars as lists and numbers, paths as strings."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def encode(name: str, value: Any) -> bytes:
    """The bytes of file `name` holding `value`, by extension.

    - .png: (H, W) uint8 or uint16 (zlib level 6), or (H, W, 3) uint8 RGB (level 1).
    - .exr: (H, W) or (H, W, 3) float32 (stored as 32-bit float, RLE-compressed, RGB order).
    - .json: a JSON-serialisable object (numpy arrays become lists).
    - .ply and anything else: bytes as given, or a trimesh mesh (binary PLY).

    Raises
    ------
    InputError
        If the value does not suit the extension.
    """
    ext = Path(name).suffix.lower()
    if ext == ".png":
        array = np.asarray(value)
        if array.dtype not in (np.uint8, np.uint16) or array.ndim not in (2, 3) or \
                (array.ndim == 3 and array.shape[2] != 3):
            raise InputError(f"{name}: expected (H, W) uint8/uint16 or (H, W, 3) uint8 RGB, got "
                             f"{array.shape} {array.dtype}")
        level = 6
        if array.ndim == 3:
            array = np.ascontiguousarray(array[..., ::-1])
            # zlib level 1: a noisy 1280x720 image.png encodes in 0.08 s instead of 0.35 s (the
            # longest part of writing a sample) and is 9% larger; diffuse.png is even smaller
            level = 1
        ok, buffer = cv2.imencode(".png", array, [cv2.IMWRITE_PNG_COMPRESSION, level])
        return buffer.tobytes()
    if ext == ".exr":
        array = np.asarray(value)
        if array.dtype != np.float32 or array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
            raise InputError(f"{name}: expected (H, W) or (H, W, 3) float32, got {array.shape} {array.dtype}")
        if array.ndim == 3:
            array = np.ascontiguousarray(array[..., ::-1])
        # RLE: lossless like the default ZIP and 3-4x faster to write (1280x720 normals 0.024 s
        # instead of 0.086 s), files 8-16 % larger (mostly runs of background zeros)
        ok, buffer = cv2.imencode(".exr", array, [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_FLOAT,
                                                  cv2.IMWRITE_EXR_COMPRESSION, cv2.IMWRITE_EXR_COMPRESSION_RLE])
        return buffer.tobytes()
    if ext == ".json":
        return (json.dumps(value, indent=1, default=json_default, allow_nan=False) + "\n").encode()
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    if hasattr(value, "export"):
        return value.export(file_type="ply", encoding="binary")
    raise InputError(f"{name}: cannot encode a {type(value).__name__}")


def decode(path: str | os.PathLike) -> Any:
    """Read a dataset file back: images as arrays (RGB for colour), JSON as objects, PLY as a mesh.

    Raises
    ------
    InputError
        If the file is missing or cannot be decoded.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path} does not exist")
    ext = path.suffix.lower()
    if ext in (".png", ".exr"):
        array = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if array is None:
            raise InputError(f"{path} could not be decoded as {ext[1:].upper()}")
        return array[..., ::-1].copy() if array.ndim == 3 else array
    if ext == ".json":
        try:
            return json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise InputError(f"{path} is not valid JSON: {error}") from None
    if ext == ".ply":
        import trimesh

        return trimesh.load(path, process=False)
    return path.read_bytes()


def read_manifest(root: str | os.PathLike, *, repair: bool = False) -> list[dict[str, Any]]:
    """The complete samples recorded in `root/manifest.jsonl`, in order.

    A torn last line (an interrupted append) is dropped; with `repair` it is also cut from the file.

    Raises
    ------
    InputError
        If a line other than the last is not a JSON object with 'id' and 'files'.
    """
    path = Path(root) / MANIFEST
    if not path.exists():
        return []
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    records, good_bytes = [], 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            good_bytes += len(line) + 1
            continue
        try:
            record = json.loads(line)
            if not isinstance(record, dict) or "id" not in record or "files" not in record:
                raise ValueError("not a sample record")
        except ValueError:
            if number == len(lines) or (number == len(lines) - 1 and not lines[-1]):
                if repair:
                    with open(path, "r+b") as handle:
                        handle.truncate(good_bytes)
                break
            raise InputError(f"{path}, line {number}: not a sample record (expected a JSON object "
                             "with 'id' and 'files'); the manifest is damaged") from None
        records.append(record)
        good_bytes += len(line) + 1
    return records


class DatasetWriter:
    """Writes samples into a dataset folder, atomically, and records them in the manifest.

    Parameters
    ----------
    root : path
        The dataset folder.
    dataset : dict
        The `dataset.json` object (resolved config, versions, seed).
    resume : bool
        Continue a dataset already in `root`; its `dataset.json` must equal `dataset` in every key
        but 'created'. Without it `root` must be empty or absent.

    Raises
    ------
    InputError
        If `root` holds another dataset, or a dataset while `resume` is False.
    """

    def __init__(self, root: str | os.PathLike, dataset: Mapping[str, Any], *, resume: bool = False):
        self.root = Path(root)
        self.samples = self.root / "samples"
        existing = self.root / DATASET_JSON
        if existing.exists():
            if not resume:
                raise InputError(f"{self.root} already holds a dataset; pass --resume to complete "
                                 "it, or choose another --out")
            old = decode(existing)
            a = {k: v for k, v in old.items() if k != "created"}
            b = json.loads(encode("x.json", {k: v for k, v in dataset.items() if k != "created"}))
            if a != b:
                changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
                raise InputError(f"{existing} was made with other settings (differs in {changed}); "
                                 "resume with the same scene, seed and options, or use a new --out")
        elif self.root.exists() and any(self.root.iterdir()):
            raise InputError(f"{self.root} is not empty and holds no dataset.json; choose an empty "
                             "or new folder for --out")
        self.samples.mkdir(parents=True, exist_ok=True)
        if not existing.exists():
            self._atomic(existing, encode(DATASET_JSON, dict(dataset)))
        self.records = read_manifest(self.root, repair=True)
        self.done = {r["id"] for r in self.records}
        for leftover in self.samples.iterdir():  # partial folders, or complete but unrecorded ones
            if leftover.name.startswith(".") or leftover.name not in self.done:
                shutil.rmtree(leftover) if leftover.is_dir() else leftover.unlink()

    @staticmethod
    def _atomic(path: Path, data: bytes) -> None:
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)

    def write_sample(self, sample_id: str, files: Mapping[str, Any], record: Mapping[str, Any]) -> dict:
        """Write one sample folder and append its manifest line.

        Parameters
        ----------
        sample_id : str
            Folder name, e.g. '000042'.
        files : mapping
            File name -> value, encoded by `encode`.
        record : mapping
            Manifest fields besides 'id' and 'files' (seed, tooth, view, ...).

        Returns
        -------
        dict
            The manifest record.

        Raises
        ------
        InputError
            If the id is already complete or not a plain folder name.
        """
        if not sample_id or "/" in sample_id or sample_id.startswith("."):
            raise InputError(f"sample id {sample_id!r} must be a plain folder name")
        if sample_id in self.done:
            raise InputError(f"sample {sample_id} is already in {self.root / MANIFEST}")
        partial = self.samples / f".{sample_id}.partial"
        if partial.exists():
            shutil.rmtree(partial)
        partial.mkdir()
        hashes = {}
        # PNG/EXR encoding and hashing release the GIL: encode the files side by side (the bytes do
        # not depend on it), which halves the writer's share of a sample on 2 cores
        names = list(files)

        def _encoded(name: str) -> tuple[bytes, str]:
            data = encode(name, files[name])
            return data, hashlib.sha256(data).hexdigest()

        with ThreadPoolExecutor(max_workers=max(1, min(len(names), os.cpu_count() or 1))) as pool:
            for name, (data, digest) in zip(names, pool.map(_encoded, names)):
                (partial / name).write_bytes(data)
                hashes[name] = digest
        os.replace(partial, self.samples / sample_id)
        line = {"id": sample_id, **{k: v for k, v in record.items() if k not in ("id", "files")},
                "files": hashes}
        text = json.dumps(line, default=json_default, allow_nan=False) + "\n"
        with open(self.root / MANIFEST, "a", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        self.done.add(sample_id)
        self.records.append(line)
        return line


@dataclass
class VerifyReport:
    """What `verify` found. `problems` maps a sample id (or 'dataset') to what is wrong with it."""

    n_samples: int
    problems: dict[str, list[str]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems


def verify(root: str | os.PathLike, *, required: Iterable[str] = SAMPLE_FILES) -> VerifyReport:
    """Check every file of every manifest sample against its sha256, and look for strays.

    Raises
    ------
    InputError
        If `root` is not a dataset (no dataset.json).
    """
    root = Path(root)
    if not (root / DATASET_JSON).exists():
        raise InputError(f"{root} is not a dataset: it has no {DATASET_JSON}")
    records = read_manifest(root)
    report = VerifyReport(n_samples=len(records))
    required = tuple(required)
    seen = set()
    for record in records:
        sid, problems = record["id"], []
        if sid in seen:
            problems.append("appears twice in the manifest")
        seen.add(sid)
        folder = root / "samples" / sid
        for name in required:
            if name not in record["files"]:
                problems.append(f"{name} missing from its manifest record")
        for name, digest in record["files"].items():
            path = folder / name
            if not path.exists():
                problems.append(f"{name} missing")
            elif hashlib.sha256(path.read_bytes()).hexdigest() != digest:
                problems.append(f"{name} changed (sha256 differs from the manifest)")
        if problems:
            report.problems[sid] = problems
    samples = root / "samples"
    if samples.exists():
        strays = sorted(p.name for p in samples.iterdir() if p.name not in seen)
        if strays:
            report.problems["dataset"] = [f"folders not in the manifest: {', '.join(strays)}"]
    return report
