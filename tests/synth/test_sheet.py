import numpy as np
import pytest
import trimesh

from synth.core.errors import InputError
from synth.teeth.sheet import contact_sheet, render_views, write_contact_sheet


def _object_bbox(tile):
    """Height and width in pixels of the non-background part of a tile."""
    ys, xs = np.nonzero(np.any(tile < 235, axis=2))
    return ys.max() - ys.min() + 1, xs.max() - xs.min() + 1


def test_views_show_a_box_with_its_true_proportions():
    box = trimesh.creation.box(extents=(2.0, 6.0, 1.0))
    (occlusal, buccal), = render_views([box], views=("occlusal", "buccal"), tile_px=128)
    h, w = _object_bbox(occlusal)   # looking down Z with +Y up: 6 tall, 2 wide
    assert 2.5 < h / w < 3.5
    h, w = _object_bbox(buccal)     # from +X, 14 deg above: 6 wide, 1 tall plus a sliver of the top
    assert 0.15 < h / w < 0.35


def test_all_meshes_share_one_scale():
    small, large = trimesh.creation.icosphere(radius=1.0), trimesh.creation.icosphere(radius=3.0)
    (s,), (big,) = render_views([small, large], views=("occlusal",), tile_px=128)
    ratio = _object_bbox(big)[1] / _object_bbox(s)[1]
    assert 2.6 < ratio < 3.4


def test_contact_sheet_lays_out_cells_and_writes_png(tmp_path):
    meshes = [trimesh.creation.icosphere(radius=r) for r in (1.0, 2.0, 3.0)]
    sheet = contact_sheet(meshes, ["a", "b", "c"], views=("occlusal", "oblique"), tile_px=64, columns=2)
    assert sheet.shape == (2 * (64 + 18), 2 * 2 * 64, 3)
    path = write_contact_sheet(sheet, tmp_path / "sheet.png")
    assert path.stat().st_size > 1000 and not list(tmp_path.glob(".*tmp"))


def test_contact_sheet_errors_name_the_problem(tmp_path):
    sphere = trimesh.creation.icosphere()
    with pytest.raises(InputError, match="no meshes"):
        contact_sheet([], [])
    with pytest.raises(InputError, match="1 labels for 2 meshes"):
        contact_sheet([sphere, sphere], ["x"])
    with pytest.raises(InputError, match="not known"):
        render_views([sphere], views=("top",))
    with pytest.raises(InputError, match="has no faces"):
        render_views([trimesh.Trimesh()], views=("occlusal",))
    with pytest.raises(InputError, match="should end in .png"):
        write_contact_sheet(np.zeros((4, 4, 3), np.uint8), tmp_path / "s.jpg")
    with pytest.raises(InputError, match="is a folder"):
        write_contact_sheet(np.zeros((4, 4, 3), np.uint8), tmp_path)
    # a missing folder is made, as every command makes its output folders
    written = write_contact_sheet(np.zeros((4, 4, 3), np.uint8), tmp_path / "new" / "deeper" / "s.png")
    assert written.is_file() and written.parent.name == "deeper"
