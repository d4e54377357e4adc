"""bench/mirror_crowns.py: the reflection of a crown, its file names, and bad pairs."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from bench.mirror_crowns import main, mirror_pair, mirrored
from synth.core.errors import InputError
from synth.teeth.files import IOSSource


def test_the_mirror_reflects_x_and_keeps_the_normals_outward():
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    box.apply_translation([5.0, 1.0, -2.0])
    out = mirrored(box)
    np.testing.assert_allclose(out.vertices, box.vertices * [-1, 1, 1])
    assert out.volume == pytest.approx(box.volume) and out.volume > 0    # reversed faces: still outward
    np.testing.assert_allclose(out.center_mass, box.center_mass * [-1, 1, 1], atol=1e-9)
    # a face normal's x flips, the others stay
    np.testing.assert_allclose(out.face_normals, box.face_normals * [-1, 1, 1], atol=1e-12)


def test_main_writes_the_crowns_an_ios_source_reads_as_the_other_tooth(tmp_path):
    src = tmp_path / "crowns"
    src.mkdir()
    crown = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    crown.vertices[:, 0] *= 1.3
    crown.apply_translation([-22.0, 0.5, -13.0])            # where a 16 sits, patient's right
    crown.export(src / "Ref_Mesh_Tag=0_FDI=16.obj")
    out = tmp_path / "mirrored"
    assert main([str(src), str(out), "--pair", "16:26"]) == 0
    written = trimesh.load(out / "Ref_Mesh_Tag=0_FDI=26.obj", process=False, force="mesh")
    np.testing.assert_allclose(written.vertices, np.asarray(crown.vertices) * [-1, 1, 1], atol=1e-6)
    assert written.volume > 0
    assert IOSSource(out, frame="arch").available() == (26,)


@pytest.mark.parametrize("pair, message", [("16-26", "expected SRC:DST"), ("16:19", "not a permanent tooth"),
                                           ("16:36", "same tooth of the two sides"),
                                           ("16:17", "same tooth of the two sides"),
                                           ("16:16", "same tooth of the two sides")])
def test_bad_pairs_are_refused(tmp_path, pair, message, capsys):
    with pytest.raises(SystemExit):
        main([str(tmp_path), str(tmp_path / "o"), "--pair", pair])
    assert message in capsys.readouterr().err


def test_a_missing_crown_is_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([str(tmp_path), str(tmp_path / "o"), "--pair", "35:45"])
    assert "Ref_Mesh_Tag=0_FDI=35.obj: no such crown" in capsys.readouterr().err
    with pytest.raises(InputError):
        mirror_pair(tmp_path, tmp_path / "o", 35, 45)
