"""Benchmark data: a patient's contralateral crowns mirrored into the teeth the methods know.

A validation split should hold new teeth, yet the shipped priors know teeth 26 and 45 only. A crown
of the other side of the same arch, mirrored across the arch's midline (x -> -x in the arch frame of
the sjtu-teeth crowns: x patient's left, y up, z anterior), is a crown of the known tooth from the
same patient (16 -> 26, 35 -> 45): a patient-like case that no test suite holds. The faces are
reversed with the reflection so that the normals still point out (the volume stays positive).

Each ``--pair SRC:DST`` reads ``Ref_Mesh_Tag=<tag>_FDI=<SRC>.obj`` from the source folder and writes
``Ref_Mesh_Tag=<tag>_FDI=<DST>.obj`` into the output folder, which an ``ios:OUT?frame=arch`` tooth
source then reads like the original crowns:

    python bench/mirror_crowns.py ../shared/data/sjtu-teeth/crowns/patient0 OUT --pair 16:26 --pair 35:45
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import trimesh

if not __package__:
    # run as `python bench/mirror_crowns.py`: bench/ leads sys.path and its recon.py would shadow the
    # recon package; put the repository there instead
    _here = Path(__file__).resolve().parent
    sys.path[:] = [str(_here.parent)] + [p for p in sys.path if Path(p or ".").resolve() != _here]

from synth.core.errors import InputError  # noqa: E402
from synth.core.io import atomic_write  # noqa: E402
from synth.core.fdi import is_upper, validate_fdi  # noqa: E402

__all__ = ["mirrored", "mirror_pair", "main"]


def mirrored(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """`mesh` reflected across the plane x = 0, its faces reversed (outward normals kept)."""
    vertices = np.asarray(mesh.vertices, np.float64).copy()
    vertices[:, 0] *= -1.0
    return trimesh.Trimesh(vertices, np.asarray(mesh.faces)[:, ::-1], process=False)


def _parse_pair(text: str) -> tuple[int, int]:
    src, sep, dst = text.partition(":")
    try:
        pair = int(src), int(dst)
    except ValueError:
        pair = None
    if not sep or pair is None:
        raise InputError(f"--pair {text!r}: expected SRC:DST FDI numbers, e.g. 16:26")
    for fdi in pair:
        validate_fdi(fdi, what=f"--pair {text!r}:")
    same_side = pair[0] // 10 == pair[1] // 10
    if same_side or is_upper(pair[0]) != is_upper(pair[1]) or pair[0] % 10 != pair[1] % 10:
        raise InputError(f"--pair {text!r}: the two teeth must be the same tooth of the two sides of one "
                         "arch (16:26, 35:45, ...)")
    return pair


def mirror_pair(source: Path, out: Path, src: int, dst: int, *, tag: str = "0") -> Path:
    """Write the mirrored crown of tooth `src` as tooth `dst`; the written path."""
    path = source / f"Ref_Mesh_Tag={tag}_FDI={src}.obj"
    if not path.is_file():
        raise InputError(f"{path}: no such crown; expected the sjtu-teeth layout "
                         f"(Ref_Mesh_Tag=<tag>_FDI=<n>.obj) in {source}")
    mesh = trimesh.load(path, process=False, force="mesh")
    if not len(mesh.faces):
        raise InputError(f"{path}: no faces")
    target = out / f"Ref_Mesh_Tag={tag}_FDI={dst}.obj"
    atomic_write(target, mirrored(mesh).export(file_type="obj"))
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source", type=Path, help="folder of Ref_Mesh_Tag=<tag>_FDI=<n>.obj crowns")
    parser.add_argument("out", type=Path, help="folder to write the mirrored crowns into")
    parser.add_argument("--pair", action="append", required=True, metavar="SRC:DST",
                        help="mirror tooth SRC into tooth DST (repeat)")
    parser.add_argument("--tag", default="0", help="the files' tag (default 0)")
    args = parser.parse_args(argv)
    try:
        pairs = [_parse_pair(p) for p in args.pair]
        args.out.mkdir(parents=True, exist_ok=True)
        for src, dst in pairs:
            print(f"{src} -> {dst}: {mirror_pair(args.source, args.out, src, dst, tag=args.tag)}")
    except InputError as error:
        parser.error(str(error))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
