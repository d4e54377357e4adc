"""Dataset I/O: atomic sample folders, `manifest.jsonl`, `dataset.json`, resume and verification.

Layout (README, "Datasets"):

    DATASET/
      dataset.json      resolved scene config, tool versions, seed
      manifest.jsonl    one line per COMPLETE sample: {"id", "seed", ..., "files": {name: sha256},
                        "line_sha256"}
      samples/<id>/     image.png, diffuse.png, highlight.png, mask.png, labels.png, depth.exr,
                        normals.exr, camera.json, tooth.ply, scene.json, and .sample.json (the
                        sample's own record: its manifest line without line_sha256)

A sample is written into `samples/.<id>.partial/` (its `.sample.json` first, as a stub that marks
the folder as toothbench's), renamed into place in one `os.replace`, and only then appended to the
manifest (one line, flushed and fsynced). Each line's `line_sha256` chains it to the line before
(the first to dataset.json), so `verify` sees an edited field, a swapped or removed line and an
edited dataset.json. After an interruption, resume (`DatasetWriter(resume=True)`) removes only
what this writer can prove it wrote, re-adopts a complete sample whose line was lost, and leaves
everything else alone.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import warnings
from collections.abc import Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from synth.core.errors import InputError
from synth.core.io import append_line, atomic_write, temporary_name
from synth.core.paths import SAFE_NAME_RULE, confined, is_safe_name, safe_name

__all__ = ["SampleFile", "SAMPLE_FILES", "SAMPLE_RECORD", "LINE_HASH", "json_default", "encode", "decode",
           "line_hash", "DatasetWriter", "DatasetWarning", "read_manifest", "sample_folder", "VerifyReport",
           "verify", "dataset_sample_files", "sha256_file"]

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # read when OpenCV first codes an EXR
import cv2  # noqa: E402

class SampleFile(StrEnum):
    """The files of a sample folder, by role (the README's 'Datasets' gives each one's content)."""

    IMAGE = "image.png"
    DIFFUSE = "diffuse.png"
    HIGHLIGHT = "highlight.png"
    MASK = "mask.png"
    LABELS = "labels.png"
    DEPTH = "depth.exr"
    NORMALS = "normals.exr"
    CAMERA = "camera.json"
    TOOTH = "tooth.ply"
    SCENE = "scene.json"


SAMPLE_FILES: tuple[str, ...] = tuple(f.value for f in SampleFile)
MANIFEST = "manifest.jsonl"
DATASET_JSON = "dataset.json"
#: A sample folder's own record: its manifest line without `LINE_HASH` (marks it as toothbench's).
SAMPLE_RECORD = ".sample.json"
#: The manifest field that chains each line to the one before (see `line_hash`).
LINE_HASH = "line_sha256"
_PARTIAL_SUFFIX = ".partial"
_PARTIAL = re.compile(r"\.([A-Za-z0-9][A-Za-z0-9._-]{0,127})\.partial")
_HEX64 = re.compile(r"[0-9a-f]{64}")


def dataset_sample_files(info: Mapping[str, Any]) -> tuple[str, ...]:
    """The files every sample of a dataset holds: its dataset.json's ``sample_files`` (a dataset of
    real photographs lists the few a photo can have), else all of `SAMPLE_FILES` (a render)."""
    listed = info.get("sample_files")
    if isinstance(listed, list) and listed and all(isinstance(n, str) and n in SAMPLE_FILES for n in listed):
        return tuple(listed)
    return SAMPLE_FILES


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
                                                  cv2.IMWRITE_EXR_COMPRESSION,
                                                  cv2.IMWRITE_EXR_COMPRESSION_RLE])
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
    if not path.is_file():
        raise InputError(f"{path} is not a regular file (a folder?); expected a "
                         f"{path.suffix[1:].upper()} file")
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


# -- the manifest ---------------------------------------------------------------------------------

def _plain(record: Mapping[str, Any]) -> dict[str, Any]:
    """`record` as JSON would give it back (numpy values as numbers, tuples as lists)."""
    return json.loads(json.dumps(dict(record), default=json_default, allow_nan=False))


def line_hash(previous: str, record: Mapping[str, Any]) -> str:
    """The `line_sha256` of a manifest line: sha256 of the previous line's `line_sha256` (for the first
    line, the sha256 of dataset.json's bytes), a newline, and this line's JSON without the field
    (keys sorted, no spaces). It covers the line's metadata, the order of the lines and dataset.json.
    """
    body = {k: v for k, v in record.items() if k != LINE_HASH}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), default=json_default, allow_nan=False)
    return hashlib.sha256(previous.encode() + b"\n" + text.encode()).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """The sha256 of a file's bytes (hex), read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass
class _Manifest:
    """A parsed manifest: its records, what is wrong with it, and the length of its intact part."""

    records: list[dict[str, Any]]
    line_numbers: list[int]
    problems: list[str]          # structure or confinement: the line cannot be trusted at all
    chain_problems: list[str]    # a line whose line_sha256 does not match (edited, swapped, ...)
    torn: bool                   # the last line is an interrupted append
    good_bytes: int


def _record_problem(record: Any) -> str | None:
    if not isinstance(record, dict):
        return "not a JSON object"
    if "id" not in record or "files" not in record:
        return "not a sample record (expected a JSON object with 'id' and 'files')"
    if not is_safe_name(record["id"]):
        return f"id {record['id']!r} is not {SAFE_NAME_RULE}"
    files = record["files"]
    if not isinstance(files, dict):
        return f"'files' is a {type(files).__name__}, expected an object of file name -> sha256"
    for name, digest in files.items():
        if not is_safe_name(name):
            return f"file name {name!r} is not {SAFE_NAME_RULE}"
        if name == SAMPLE_RECORD:
            return f"file name {name!r} is reserved for the sample's own record"
        if not (isinstance(digest, str) and _HEX64.fullmatch(digest)):
            return f"files[{name!r}]: {digest!r} is not a sha256 (64 hex digits)"
    return None


def _parse_manifest(root: Path) -> _Manifest:
    path = root / MANIFEST
    parsed = _Manifest([], [], [], [], False, 0)
    if not path.exists() and not path.is_symlink():
        return parsed
    if path.is_symlink() or not path.is_file():
        parsed.problems.append(f"{MANIFEST} is not a regular file")
        return parsed
    raw = path.read_bytes()
    lines = raw.split(b"\n")
    last = len(lines) - (1 if not lines[-1] else 0)  # the number of the last line with content
    info = root / DATASET_JSON
    previous = sha256_file(info) if info.is_file() and not info.is_symlink() else ""
    seen: set[str] = set()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            if number < last:
                parsed.problems.append(f"{MANIFEST} line {number}: empty (lines were removed?)")
            parsed.good_bytes += len(line) + 1
            continue
        if number == last and not raw.endswith(b"\n"):
            # an append cut short by an interruption (even one that lacks only its newline: the
            # next append would join it); its sample folder, if renamed, is re-adopted
            parsed.torn = True
            break
        try:
            record = json.loads(line)
        except (ValueError, UnicodeDecodeError):
            record = None
        problem = "not valid JSON" if record is None else _record_problem(record)
        if problem:
            parsed.problems.append(f"{MANIFEST} line {number}: {problem}")
            if isinstance(record, dict) and isinstance(record.get(LINE_HASH), str):
                previous = record[LINE_HASH]  # so the lines after it are judged on their own
            continue
        if record["id"] in seen:
            parsed.problems.append(f"{MANIFEST} line {number}: sample {record['id']} appears twice")
        seen.add(record["id"])
        stored = record.get(LINE_HASH)
        expected = line_hash(previous, record)
        if stored is None:
            parsed.chain_problems.append(f"{MANIFEST} line {number} (sample {record['id']}): has no "
                                         f"{LINE_HASH} (written by an older toothbench); regenerate "
                                         "the dataset to protect its metadata")
        elif stored != expected:
            parsed.chain_problems.append(
                f"{MANIFEST} line {number} (sample {record['id']}): {LINE_HASH} does not match: the "
                "line, a line before it or dataset.json was edited, or lines were swapped or removed")
        previous = stored if isinstance(stored, str) else expected
        parsed.records.append(record)
        parsed.line_numbers.append(number)
        parsed.good_bytes += len(line) + 1
    return parsed


def read_manifest(root: str | os.PathLike, *, repair: bool = False) -> list[dict[str, Any]]:
    """The complete samples recorded in `root/manifest.jsonl`, in order.

    Every record's id and file names are checked to be plain names (`synth.core.paths.SAFE_NAME`), so a
    reader may join them onto the dataset folder (`sample_folder`). A torn last line (an
    interrupted append) is dropped; with `repair` it is also cut from the file. The `line_sha256`
    chain is checked by `verify` and by a resumed `DatasetWriter`, not here.

    Raises
    ------
    InputError
        If a line other than a torn last one is not a sample record, names an unsafe id or file,
        or repeats an id.
    """
    root = Path(root)
    parsed = _parse_manifest(root)
    if parsed.problems:
        raise InputError(f"{root / MANIFEST} is damaged: {parsed.problems[0]}"
                         + (f" (and {len(parsed.problems) - 1} more)" if len(parsed.problems) > 1 else "")
                         + "; run 'toothbench verify' on the dataset")
    if repair and parsed.torn:
        with open(root / MANIFEST, "r+b") as handle:
            handle.truncate(parsed.good_bytes)
    return parsed.records


def sample_folder(root: str | os.PathLike, record: Mapping[str, Any] | str) -> Path:
    """``root/samples/<id>`` of a manifest record (or id), confined to the dataset.

    Raises
    ------
    InputError
        If the id is not a plain name or the folder resolves outside ``root/samples``.
    """
    sid = record if isinstance(record, str) else record.get("id")
    sid = safe_name(sid, what="sample id")
    return confined(Path(root) / "samples", sid, what=f"sample {sid}")


def _read_own_record(folder: Path) -> dict[str, Any] | None:
    """The record a sample folder holds of itself (its `.sample.json`), or None if it has none."""
    marker = folder / SAMPLE_RECORD
    if marker.is_symlink() or not marker.is_file():
        return None
    try:
        record = json.loads(marker.read_bytes())
    except (ValueError, UnicodeDecodeError, OSError):
        return {}
    return record if isinstance(record, dict) else {}


def _files_match(folder: Path, files: Mapping[str, str]) -> bool:
    for name, digest in files.items():
        path = folder / name
        if path.is_symlink() or not path.is_file() or sha256_file(path) != digest:
            return False
    return True


# -- writing --------------------------------------------------------------------------------------

class DatasetWarning(UserWarning):
    """Something in a dataset folder that toothbench did not write and leaves alone."""


class DatasetWriter:
    """Writes samples into a dataset folder, atomically, and records them in the manifest.

    Nothing is created until the first sample is written, so a run that fails before that leaves
    no folder behind. Each sample is written into ``samples/.<id>.partial/`` with its own record
    (`.sample.json`: the manifest line without `line_sha256`, written first as a stub and last in
    full), renamed into place, then appended to the manifest.

    With `resume`, nothing is touched until the whole folder has been checked:

    - a manifest damaged beyond a torn last line, or whose `line_sha256` chain is broken, stops
      the run (`InputError`);
    - `.<id>.partial` folders holding a `.sample.json` (or nothing) are removed: this writer made
      them; one that also holds files a sample does not have stops the run, naming them;
    - a sample folder that is not in the manifest but holds its own record is re-adopted (its line
      is appended) when every file matches that record, and removed (it is this writer's, and
      damaged) when not; one that holds other files too stops the run, naming them;
    - everything else (a user's notes or annotations in ``samples/``, say) is left alone, with a
      `DatasetWarning`; if it sits where a sample must be written, `reserve` refuses it;
    - the samples already in the manifest are kept as they are, not read again (`verify` reads
      every byte); one with a file or its folder visibly missing gets a `DatasetWarning`.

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
        If `root` is a file, holds another dataset, a dataset while `resume` is False, a damaged
        manifest, or a sample folder of this dataset with foreign files in it.
    """

    def __init__(self, root: str | os.PathLike, dataset: Mapping[str, Any], *, resume: bool = False):
        self.root = Path(root)
        self.samples = self.root / "samples"
        self._dataset = dict(dataset)
        self._created = False
        self.written = 0
        if self.root.exists() and not self.root.is_dir():
            raise InputError(f"--out {self.root} is a file; give a folder (new, empty, or a dataset "
                             "to resume)")
        existing = self.root / DATASET_JSON
        self.records: list[dict[str, Any]] = []
        remove: list[Path] = []
        adopt: list[dict[str, Any]] = []
        torn = False
        if existing.exists() or existing.is_symlink():
            if not resume:
                raise InputError(f"{self.root} already holds a dataset; pass --resume to complete "
                                 "it, or choose another --out")
            if existing.is_symlink() or not existing.is_file():
                raise InputError(f"{existing} is not a regular file; this folder is not a dataset "
                                 "toothbench can resume")
            old = decode(existing)
            if not isinstance(old, dict):
                raise InputError(f"{existing} holds a {type(old).__name__}, expected the JSON object "
                                 "toothbench writes; the dataset is damaged")
            a = {k: v for k, v in old.items() if k != "created"}
            b = json.loads(encode("x.json", {k: v for k, v in dataset.items() if k != "created"}))
            if a != b:
                changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
                raise InputError(f"{existing} was made with other settings (differs in {changed}); "
                                 "resume with the same scene, seed and options, or use a new --out")
            parsed = _parse_manifest(self.root)
            trouble = parsed.problems + parsed.chain_problems
            if trouble:
                raise InputError(f"{self.root / MANIFEST} is damaged, so nothing was changed: "
                                 f"{trouble[0]}" + (f" (and {len(trouble) - 1} more)" if len(trouble) > 1
                                                    else "")
                                 + "; run 'toothbench verify' to see every problem")
            self.records, torn = parsed.records, parsed.torn
            remove, adopt = self._plan_resume({r["id"] for r in self.records})
            self._warn_damaged()
            self._created = True
        elif self.root.is_dir() and any(self.root.iterdir()):
            raise InputError(f"{self.root} is not empty and holds no dataset.json; choose an empty "
                             "or new folder for --out")
        self._root_existed = self.root.exists()
        # checked: now change things
        if torn:
            read_manifest(self.root, repair=True)
        for leftover in remove:
            shutil.rmtree(leftover)
        stale = self.root / temporary_name(DATASET_JSON).name  # an interrupted atomic write of ours
        if stale.is_file() and not stale.is_symlink():
            stale.unlink()
        self.done = {r["id"] for r in self.records}
        for record in adopt:
            self._append(record)

    # -- resume --------------------------------------------------------------------------------

    def _plan_resume(self, done: set[str]) -> tuple[list[Path], list[dict[str, Any]]]:
        """(folders to remove, records to re-adopt) for a resume, or an error; changes nothing."""
        if not self.samples.exists():
            return [], []
        if self.samples.is_symlink() or not self.samples.is_dir():
            raise InputError(f"{self.samples} is not a folder; the dataset is damaged")
        remove, adopt, foreign = [], [], []
        for entry in sorted(self.samples.iterdir()):
            name = entry.name
            if name in done:
                continue
            if entry.is_symlink() or not entry.is_dir():
                foreign.append(name)
                continue
            partial = _PARTIAL.fullmatch(name)
            if partial:
                contents = {p.name for p in entry.iterdir()}
                if not contents:
                    remove.append(entry)  # killed right after its mkdir
                    continue
                own = _read_own_record(entry)
                if own is None:
                    foreign.append(name)
                    continue
                listed = own.get("files") if isinstance(own.get("files"), dict) else {}
                ours = {SAMPLE_RECORD, *SAMPLE_FILES, *listed}
                extra = sorted(contents - ours)
                if extra:
                    raise InputError(f"{entry} is a sample this dataset's writer left unfinished, and it "
                                     f"holds files toothbench did not write: {', '.join(extra)}; move "
                                     "them out of the folder, then resume")
                remove.append(entry)
                continue
            own = _read_own_record(entry)
            if own is None:
                foreign.append(name)
                continue
            known = set(own.get("files", {}) if isinstance(own.get("files"), dict) else {})
            extra = sorted(p.name for p in entry.iterdir() if p.name not in known | {SAMPLE_RECORD})
            if extra:
                raise InputError(f"{entry} is a sample of this dataset missing from the manifest, and "
                                 f"holds files toothbench did not write: {', '.join(extra)}; move "
                                 "them out of the folder, then resume")
            if own.get("id") == name and _record_problem(own) is None and _files_match(entry, own["files"]):
                adopt.append({k: v for k, v in own.items() if k != LINE_HASH})
            else:
                remove.append(entry)  # written by this writer (it holds the record), and damaged
        if foreign:
            warnings.warn(f"{self.samples} holds {len(foreign)} entr{'y' if len(foreign) == 1 else 'ies'} "
                          f"toothbench did not write, left alone: {', '.join(foreign[:8])}"
                          + (" ..." if len(foreign) > 8 else "") + " ('toothbench verify' reports them)",
                          DatasetWarning, stacklevel=3)
        return remove, adopt

    def _warn_damaged(self) -> None:
        """A cheap look (no hashing) at the complete samples: resume does not render them again,
        so say when one is visibly damaged; `verify` reads every byte."""
        damaged = []
        for record in self.records:
            folder = self.samples / record["id"]
            if folder.is_symlink() or not folder.is_dir() or any(
                    (folder / name).is_symlink() or not (folder / name).is_file()
                    for name in record["files"]):
                damaged.append(record["id"])
        if damaged:
            warnings.warn(f"{len(damaged)} complete sample(s) of the manifest are damaged (a file or "
                          f"folder missing or replaced): {', '.join(damaged[:8])}"
                          + (" ..." if len(damaged) > 8 else "") + "; resume does not render complete "
                          "samples again: 'toothbench verify' lists every problem", DatasetWarning,
                          stacklevel=3)

    def reserve(self, sample_ids: Iterable[str]) -> None:
        """Check that every sample id can be written: a plain name, not yet complete, and nothing in
        its place. Call it before the work so a collision stops the run before any rendering.

        Raises
        ------
        InputError
            Naming the first id that is not a plain name, or whose folder (or partial folder) is
            taken by something this writer did not write.
        """
        for sid in sample_ids:
            safe_name(sid, what="sample id")
            if sid in self.done:
                continue
            for path in (self.samples / sid, self.samples / f".{sid}{_PARTIAL_SUFFIX}"):
                if path.exists() or path.is_symlink():
                    raise InputError(f"{path} is in the way of sample {sid} and was not written by "
                                     "this dataset's writer; move it away, then run again")

    # -- writing -------------------------------------------------------------------------------

    def _ensure_created(self) -> None:
        if self._created:
            return
        self.samples.mkdir(parents=True, exist_ok=True)
        atomic_write(self.root / DATASET_JSON, encode(DATASET_JSON, self._dataset))
        self._created = True

    def _append(self, record: Mapping[str, Any]) -> dict[str, Any]:
        path = self.root / MANIFEST
        previous = (self.records[-1].get(LINE_HASH) if self.records else None) or \
            sha256_file(self.root / DATASET_JSON)
        line = {**record, LINE_HASH: line_hash(previous, _plain(record))}
        text = json.dumps(line, default=json_default, allow_nan=False) + "\n"
        append_line(path, text.removesuffix("\n"))
        line = _plain(line)
        self.done.add(line["id"])
        self.records.append(line)
        return line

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
            If the id is already complete, not a plain folder name, or its place is taken; or a
            file name is not a plain name.
        """
        if not is_safe_name(sample_id):
            raise InputError(f"sample id {sample_id!r} must be a plain folder name: {SAFE_NAME_RULE}")
        if sample_id in self.done:
            raise InputError(f"sample {sample_id} is already in {self.root / MANIFEST}")
        files = {str(n) if isinstance(n, str) else n: v for n, v in files.items()}  # SampleFile: plain names
        for name in files:
            if not is_safe_name(name) or name == SAMPLE_RECORD:
                raise InputError(f"sample {sample_id}: file name {name!r} must be {SAFE_NAME_RULE}")
        self.reserve([sample_id])
        self._ensure_created()
        partial = self.samples / f".{sample_id}{_PARTIAL_SUFFIX}"
        partial.mkdir()
        try:
            # the stub marks the folder as this writer's before anything else is in it
            (partial / SAMPLE_RECORD).write_bytes(encode(SAMPLE_RECORD, {"id": sample_id, "partial": True}))
            hashes = {}
            # PNG/EXR encoding and hashing release the GIL: encode the files side by side (the bytes
            # do not depend on it), which halves the writer's share of a sample on 2 cores
            names = list(files)

            def _encoded(name: str) -> tuple[bytes, str]:
                data = encode(name, files[name])
                return data, hashlib.sha256(data).hexdigest()

            with ThreadPoolExecutor(max_workers=max(1, min(len(names), os.cpu_count() or 1))) as pool:
                for name, (data, digest) in zip(names, pool.map(_encoded, names)):
                    (partial / name).write_bytes(data)
                    hashes[name] = digest
            own = {"id": sample_id,
                   **{k: v for k, v in record.items() if k not in ("id", "files", LINE_HASH)},
                   "files": hashes}
            (partial / SAMPLE_RECORD).write_bytes(encode(SAMPLE_RECORD, own))
            os.replace(partial, self.samples / sample_id)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
        line = self._append(own)
        self.written += 1
        return line

    def abandon(self) -> None:
        """After a failed run: remove the dataset folder if this writer created it and wrote no
        sample into it (only its own files; anything else keeps the folder). A folder with samples
        stays, to be completed with resume.

        What is on disk decides, not the count of samples written: a signal that lands between a
        sample's rename (or its manifest line) and the count's update must not make a recorded
        sample's folder lose its dataset."""
        if self.written or self._root_existed or not self.root.is_dir():
            return
        manifest = self.root / MANIFEST
        if manifest.is_symlink() or (manifest.exists()
                                     and (not manifest.is_file() or manifest.stat().st_size)):
            return
        if self.samples.is_dir() and any(not _PARTIAL.fullmatch(entry.name)
                                         for entry in self.samples.iterdir()):
            return
        for name in (MANIFEST, DATASET_JSON, temporary_name(DATASET_JSON).name):
            path = self.root / name
            if path.is_file() and not path.is_symlink():
                path.unlink()
        if self.samples.is_dir() and not self.samples.is_symlink():
            for entry in self.samples.iterdir():
                if _PARTIAL.fullmatch(entry.name) and entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry, ignore_errors=True)
            with contextlib.suppress(OSError):
                self.samples.rmdir()
        with contextlib.suppress(OSError):
            self.root.rmdir()


# -- verification ---------------------------------------------------------------------------------

@dataclass
class VerifyReport:
    """What `verify` found. `problems` maps a sample id (or 'dataset') to what is wrong with it."""

    n_samples: int
    problems: dict[str, list[str]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, key: str, problem: str) -> None:
        self.problems.setdefault(key, []).append(problem)


def _check_sample(folder: Path, record: Mapping[str, Any], required: tuple[str, ...]) -> list[str]:
    problems = []
    if folder.is_symlink():
        return ["its folder is a symbolic link (a dataset holds real folders only)"]
    if not folder.exists():
        return ["its folder is missing"]
    if not folder.is_dir():
        return ["its folder is not a folder"]
    files = record["files"]
    for name in required:
        if name not in files:
            problems.append(f"{name} missing from its manifest record")
    for name, digest in files.items():
        path = folder / name
        try:
            if path.is_symlink():
                problems.append(f"{name} is a symbolic link (a dataset holds regular files only)")
            elif not path.exists():
                problems.append(f"{name} missing")
            elif not path.is_file():
                problems.append(f"{name} is not a regular file")
            elif sha256_file(path) != digest:
                problems.append(f"{name} changed (sha256 differs from the manifest)")
        except OSError as error:
            problems.append(f"{name} cannot be read ({error.strerror or error})")
    own = _read_own_record(folder)
    body = {k: v for k, v in record.items() if k != LINE_HASH}
    if own is None:
        problems.append(f"{SAMPLE_RECORD} (the sample's own record) is missing")
    elif own != body:
        differ = sorted(k for k in set(own) | set(body) if own.get(k) != body.get(k))
        problems.append(f"{SAMPLE_RECORD} differs from the manifest line in {differ}")
    try:
        extra = sorted(p.name for p in folder.iterdir() if p.name not in files and p.name != SAMPLE_RECORD)
    except OSError as error:
        extra = []
        problems.append(f"the folder cannot be listed ({error.strerror or error})")
    problems += [f"holds a file not in its manifest record: {name}" for name in extra]
    return problems


def verify(root: str | os.PathLike, *, required: Iterable[str] | None = None) -> VerifyReport:
    """Check a dataset against everything it promises.

    - dataset.json: a regular file holding a JSON object, covered by the manifest's first
      `line_sha256`;
    - manifest.jsonl: every line a sample record with a plain id and plain file names, each id
      once, the `line_sha256` chain intact (so no line's metadata was edited, no two lines were
      swapped, no line in the middle was removed, dataset.json is the one the lines were written
      under), no torn last line;
    - each sample: a real folder holding exactly its record's files plus its own record
      (`.sample.json`, equal to the manifest line), every file a regular file whose sha256
      matches, every `required` file listed (default: the dataset.json's ``sample_files`` when it
      lists them, as a dataset of real photographs does, else `SAMPLE_FILES`);
    - nothing else: extra files or folders at the top level or in ``samples/`` are reported.

    Never follows a symbolic link and never reads outside `root`.

    Returns
    -------
    VerifyReport
        `problems` by sample id ('dataset' for the dataset as a whole); empty when all is well.

    Raises
    ------
    InputError
        If `root` is not a dataset folder (no dataset.json).
    """
    root = Path(root)
    info = root / DATASET_JSON
    if not root.is_dir():
        raise InputError(f"{root} is not a folder; expected a dataset folder (with {DATASET_JSON})")
    if not info.exists() and not info.is_symlink():
        raise InputError(f"{root} is not a dataset: it has no {DATASET_JSON}")
    parsed = _parse_manifest(root)
    report = VerifyReport(n_samples=len(parsed.records))
    content = None
    if info.is_symlink() or not info.is_file():
        report.add("dataset", f"{DATASET_JSON} is not a regular file")
    else:
        try:
            content = json.loads(info.read_bytes())
            if not isinstance(content, dict):
                report.add("dataset", f"{DATASET_JSON} holds a {type(content).__name__}, expected an object")
        except (ValueError, UnicodeDecodeError):
            report.add("dataset", f"{DATASET_JSON} is not valid JSON")
    if required is None:
        required = dataset_sample_files(content) if isinstance(content, dict) else SAMPLE_FILES
        if isinstance(content, dict) and "sample_files" in content and required == SAMPLE_FILES:
            report.add("dataset", f"{DATASET_JSON}: 'sample_files' should list sample file names "
                                  f"({', '.join(SAMPLE_FILES)}); checked against all of them")
    required = tuple(required)
    for problem in parsed.problems + parsed.chain_problems:
        report.add("dataset", problem)
    if parsed.torn:
        report.add("dataset", f"{MANIFEST}: the last line is torn (an interrupted run; "
                              "'toothbench generate --resume' repairs it)")
    allowed_top = {DATASET_JSON, MANIFEST, "samples"}
    for name in sorted(p.name for p in root.iterdir() if p.name not in allowed_top):
        report.add("dataset", f"not part of a dataset: {name}")
    samples = root / "samples"
    if samples.is_symlink() or (samples.exists() and not samples.is_dir()):
        report.add("dataset", "samples is not a real folder")
        return report
    for record in parsed.records:
        problems = _check_sample(samples / record["id"], record, required)
        for problem in problems:
            report.add(record["id"], problem)
    if samples.is_dir():
        listed = {r["id"] for r in parsed.records}
        for name in sorted(p.name for p in samples.iterdir() if p.name not in listed):
            own = _read_own_record(samples / name)
            hint = " (a sample of this dataset: 'generate --resume' re-adopts it)" if own else ""
            report.add("dataset", f"in samples/ but not in the manifest: {name}{hint}")
    return report
