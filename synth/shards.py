"""Shards of a dataset for job arrays: which samples shard I of N renders, and merging the shards.

``toothbench generate SCENE --n n --shard I/N --out SHARD_DIR`` renders the samples i of 0..n-1 with
i % N == I - 1 (I counts from 1, as ``sbatch --array=1-N`` numbers ``$SLURM_ARRAY_TASK_ID``) into
its own dataset folder, recording ``"shard": {"index": I, "count": N, "n": n}`` in its dataset.json.
Sample i depends only on (scene, seed, i), so each sample folder is byte for byte the one the
unsharded run writes.

``toothbench merge SHARD_DIR... --out DIR`` (`merge_shards`) checks that the shards are one run's
(dataset.json equal in every key but 'created' and 'shard': the same scene, seed, spp, variant and
versions) and cover 1..N once each, verifies every shard (`synth.core.dataset.verify`) and that each
holds exactly its samples, then writes a new dataset in sample order: the unsharded run's
dataset.json (without 'shard', 'created' now), its sample folders copied byte for byte, and a
manifest with the unsharded run's lines, chained afresh (their ``line_sha256`` differ because
'created' does). The merge is built in a hidden folder beside DIR and renamed onto DIR when complete;
a failed or interrupted merge removes it (a merge killed outright leaves ``.DIR.*.merging``
beside DIR, to delete). The shards are only read.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from synth.core.dataset import (
    DATASET_JSON,
    LINE_HASH,
    MANIFEST,
    SAMPLE_RECORD,
    decode,
    encode,
    json_default,
    line_hash,
    read_manifest,
    verify,
)
from synth.core.errors import InputError
from synth.core.io import staged_folder

__all__ = ["MergeResult", "check_shard", "merge_shards", "parse_shard", "shard_indices"]

_SHARD_HINT = "I/N with 1 <= I <= N, e.g. 3/8 (in a Slurm job array --array=1-8: $SLURM_ARRAY_TASK_ID/8)"


def parse_shard(text: str) -> tuple[int, int]:
    """(I, N) of a ``--shard I/N`` argument.

    Raises
    ------
    InputError
        If `text` is not two integers ``I/N`` with 1 <= I <= N.
    """
    parts = str(text).strip().split("/")
    try:
        index, count = (int(p) for p in parts) if len(parts) == 2 else (None, None)
    except ValueError:
        index = count = None
    if index is None or not 1 <= index <= count:
        raise InputError(f"--shard {text!r}: expected {_SHARD_HINT}")
    return index, count


def check_shard(shard: tuple[int, int], *, n: int) -> tuple[int, int]:
    """`shard` as (int, int), checked against a run of `n` samples.

    Raises
    ------
    InputError
        If it is not (I, N) with 1 <= I <= N, or N exceeds `n` (a shard would have no sample).
    """
    try:
        index, count = (int(v) for v in shard)
    except (TypeError, ValueError):
        raise InputError(f"shard {shard!r}: expected (I, N), {_SHARD_HINT}") from None
    if not 1 <= index <= count:
        raise InputError(f"--shard {index}/{count}: expected {_SHARD_HINT}")
    if count > n:
        raise InputError(f"--shard {index}/{count} with --n {n}: {count} shards of {n} samples leave "
                         f"shard(s) {n + 1}..{count} without a sample; use at most {n} shards")
    return index, count


def shard_indices(n: int, shard: tuple[int, int] | None) -> list[int]:
    """The sample indices of 0..n-1 that `shard` (I, N) renders: i % N == I - 1 (all without one)."""
    if shard is None:
        return list(range(n))
    index, count = shard
    return list(range(index - 1, n, count))


@dataclass
class MergeResult:
    """What `merge_shards` wrote.

    Attributes
    ----------
    root : Path
        The merged dataset.
    n_samples : int
    shards : list of Path
        The shard folders, in shard order (1..N).
    """

    root: Path
    n_samples: int
    shards: list[Path]


def _shard_info(path: Path) -> dict[str, Any]:
    """A shard's dataset.json, checked to carry a well-formed 'shard' record."""
    info_path = path / DATASET_JSON
    if not path.is_dir():
        raise InputError(f"shard {path} is not a folder; give the dataset folders that "
                         "'toothbench generate --shard I/N' wrote")
    if info_path.is_symlink() or not info_path.is_file():
        raise InputError(f"shard {path} is not a dataset (no {DATASET_JSON}); give the dataset folders "
                         "that 'toothbench generate --shard I/N' wrote")
    info = decode(info_path)
    record = info.get("shard") if isinstance(info, dict) else None
    if not isinstance(record, dict):
        raise InputError(f"shard {path}: its {DATASET_JSON} has no 'shard' record, so it is not a shard "
                         "(written by 'toothbench generate --shard I/N'); merge joins the shards of "
                         "one sharded run")
    index, count, n = (record.get(k) for k in ("index", "count", "n"))
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (index, count, n)) \
            or not 1 <= index <= count <= n:
        raise InputError(f"shard {path}: {DATASET_JSON} 'shard' is {record!r}, expected "
                         "{'index': I, 'count': N, 'n': n} with 1 <= I <= N <= n; the dataset.json "
                         "was edited: render the shard again")
    return info


def _check_shards(shards: list[Path]) -> tuple[dict[str, Any], list[Path], int]:
    """(the first shard's dataset.json, the shards in shard order, n) after the checks that read
    only the dataset.json files."""
    infos = [_shard_info(path) for path in shards]
    first, first_path = infos[0], shards[0]
    count, n = first["shard"]["count"], first["shard"]["n"]
    same = {k: v for k, v in first.items() if k not in ("created", "shard")}
    by_index: dict[int, Path] = {}
    for path, info in zip(shards, infos):
        other = {k: v for k, v in info.items() if k not in ("created", "shard")}
        differ = sorted(k for k in set(same) | set(other) if same.get(k) != other.get(k))
        if differ:
            raise InputError(f"shard {path} differs from shard {first_path} in {differ} of "
                             f"{DATASET_JSON}: the shards of one dataset come from one run (the same "
                             "scene, --seed, --spp, Mitsuba variant and versions); render it again "
                             "with the other shards' settings")
        shard = info["shard"]
        if (shard["count"], shard["n"]) != (count, n):
            raise InputError(f"shard {path} is shard {shard['index']}/{shard['count']} of a run of "
                             f"{shard['n']} samples, shard {first_path} one of {count} shards of {n} "
                             "samples: give the shards of one sharded run")
        if shard["index"] in by_index:
            raise InputError(f"shards {by_index[shard['index']]} and {path} are both shard "
                             f"{shard['index']}/{count}: they overlap; give each shard once")
        by_index[shard["index"]] = path
    missing = [i for i in range(1, count + 1) if i not in by_index]
    if missing:
        left = sorted(i for k in missing for i in shard_indices(n, (k, count)))
        raise InputError(f"shard(s) {', '.join(f'{i}/{count}' for i in missing)} missing: the shards "
                         f"given are {', '.join(f'{i}/{count}' for i in sorted(by_index))}, which leave "
                         f"out samples {', '.join(map(str, left[:5]))}{' ...' if len(left) > 5 else ''}; "
                         "render the missing ones with 'toothbench generate ... --shard I/N' and give "
                         "every shard")
    return first, [by_index[i] for i in range(1, count + 1)], n


def _copy_checked(source: Path, target: Path, digest: str | None) -> None:
    data = source.read_bytes()
    if digest is not None and hashlib.sha256(data).hexdigest() != digest:
        raise InputError(f"{source} changed while it was merged (sha256 differs from its manifest); "
                         "run 'toothbench verify' on the shard and merge again")
    target.write_bytes(data)


def merge_shards(shards: Sequence[str | os.PathLike], out: str | os.PathLike, *,
                 progress: Callable[[int, int], None] | None = None) -> MergeResult:
    """Join the shards of one ``generate --shard I/N`` run into one dataset at `out` (module
    docstring): the dataset the unsharded run writes, but for 'created' and the line hashes.

    Parameters
    ----------
    shards : sequence of path
        The N shard folders, in any order.
    out : path
        A new or empty folder for the merged dataset.
    progress : callable(done, total), optional
        Called after each sample copied.

    Returns
    -------
    MergeResult

    Raises
    ------
    InputError
        Naming the shard and what is wrong: not a shard, another run's settings, another count of
        shards or samples, a shard given twice or missing, a shard that does not verify or lacks
        (or holds foreign) samples; or `out` is a file or not empty. Nothing is written then.
    """
    shards, out = [Path(s) for s in shards], Path(out)
    if not shards:
        raise InputError("no shard given; pass the N dataset folders 'toothbench generate --shard I/N' wrote")
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise InputError(f"--out {out} is a file; give a new or empty folder for the merged dataset")
    if out.is_dir() and any(out.iterdir()):
        raise InputError(f"--out {out} is not empty; merge writes a new dataset: give a new or empty folder")
    info, ordered, n = _check_shards(shards)
    count = len(ordered)
    where: dict[str, tuple[Path, dict[str, Any]]] = {}
    for index, path in enumerate(ordered, start=1):
        report = verify(path)
        if not report.ok:
            key, problems = next(iter(report.problems.items()))
            more = sum(len(p) for p in report.problems.values()) - 1
            raise InputError(f"shard {path} ({index}/{count}) does not verify: {key}: {problems[0]}"
                             + (f" (and {more} more)" if more else "") + f"; see 'toothbench verify "
                             f"{path}', and repair it with 'toothbench generate ... --shard "
                             f"{index}/{count} --resume' or render it again")
        records = read_manifest(path)
        expected = [f"{i:06d}" for i in shard_indices(n, (index, count))]
        have = [r["id"] for r in records]
        lacking = sorted(set(expected) - set(have))
        if lacking:
            raise InputError(f"shard {path} ({index}/{count}) lacks {len(lacking)} of its {len(expected)} "
                             f"samples ({', '.join(lacking[:5])}{' ...' if len(lacking) > 5 else ''}): "
                             f"it is incomplete; complete it with 'toothbench generate ... --shard "
                             f"{index}/{count} --resume'")
        foreign = sorted(set(have) - set(expected))
        if foreign:
            raise InputError(f"shard {path} ({index}/{count}) holds samples that are not its own "
                             f"({', '.join(foreign[:5])}{' ...' if len(foreign) > 5 else ''}): shard "
                             f"{index}/{count} of {n} holds the samples i with i % {count} == "
                             f"{index - 1}; render it again")
        where.update((r["id"], (path, r)) for r in records)

    def taken(error: OSError) -> str:
        return (f"--out {out} could not take the merged dataset ({error.strerror or error}): "
                "something was written into it during the merge; give a new folder")

    with staged_folder(out, tag="merging", taken=taken) as building:
        merged = {k: v for k, v in info.items() if k != "shard"}
        merged["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        data = encode(DATASET_JSON, merged)
        (building / DATASET_JSON).write_bytes(data)
        previous = hashlib.sha256(data).hexdigest()
        (building / "samples").mkdir()
        lines = []
        for i in range(n):
            sid = f"{i:06d}"
            shard, record = where[sid]
            source, target = shard / "samples" / sid, building / "samples" / sid
            target.mkdir()
            for name, digest in record["files"].items():
                _copy_checked(source / name, target / name, digest)
            _copy_checked(source / SAMPLE_RECORD, target / SAMPLE_RECORD, None)
            body = {k: v for k, v in record.items() if k != LINE_HASH}
            line = {**body, LINE_HASH: line_hash(previous, body)}
            previous = line[LINE_HASH]
            lines.append(json.dumps(line, default=json_default, allow_nan=False))
            if progress:
                progress(i + 1, n)
        with open(building / MANIFEST, "wb") as handle:
            handle.write(("\n".join(lines) + "\n").encode())
            handle.flush()
            os.fsync(handle.fileno())
    return MergeResult(out, n, ordered)
