"""The scene reference (synth.scene_reference): generated from the model, current, complete."""

from __future__ import annotations

from synth.scene_config import SceneConfig, load_scene
from synth.scene_reference import scene_fields, scene_file_keys, scene_reference

from ..conftest import REPO


def test_the_committed_reference_is_the_generated_one():
    committed = (REPO / "scenes" / "REFERENCE.md").read_text(encoding="utf-8")
    assert committed == scene_reference(), ("scenes/REFERENCE.md is stale: regenerate it with "
                                            "'python -m synth.scene_reference > scenes/REFERENCE.md'")


def test_every_field_is_described_and_in_the_default_scene_and_nothing_else_is():
    fields = {f.path: f for f in scene_fields()}
    assert [p for p, f in fields.items() if not f.description] == []
    keys = scene_file_keys(REPO / "scenes" / "default.toml")
    assert sorted(set(fields) - set(keys)) == []  # documented there, set or commented out
    assert sorted(set(keys) - set(fields)) == []  # and no key the model does not have
    # the walk reaches every section of the model, and every material kind
    sections = {p.split(".")[0] for p in fields}
    assert sections >= set(SceneConfig.model_fields) - {"name", "seed", "preset"}
    assert {"materials.<wet_enamel>.enamel_ior", "materials.<gingiva>.translucent"} <= set(fields)


def test_ranges_defaults_and_choices_come_from_the_model():
    fields = {f.path: f for f in scene_fields()}
    assert fields["render.spp"].accepts == "integer in [1, 65536]" and fields["render.spp"].default == "32"
    assert fields["render.highlight_threshold"].accepts == "number in (0, 1)"
    assert fields["camera.cone_deg"].accepts == "number or distribution in [0, 90]"
    assert fields["light.kind"].accepts == "'spot' | 'area'"
    assert fields["materials.<wet_enamel>.absorption_per_mm"].accepts == \
        "[number or distribution in [0, inf]] x 3"
    assert fields["tooth.mesh"].default == "unset"
    # the model's default, not the default scene's (which draws the cone angle)
    assert fields["camera.cone_deg"].default == str(SceneConfig().camera.cone_deg)
    assert load_scene("default").camera.cone_deg != SceneConfig().camera.cone_deg


def test_comments_are_read_per_table_with_continuation_lines(tmp_path):
    scene = tmp_path / "s.toml"
    scene.write_text('seed = 1   # the seed\n[light]\nintensity = 3.0  # bright\n'
                     '                 # and more\n# radius_mm = 0.5   # unset here\n'
                     '[materials.tooth]\ntype = "wet_enamel"\nenamel_ior = 1.6  # index\n')
    keys = scene_file_keys(scene)
    assert keys == {"seed": "the seed", "light.intensity": "bright and more", "light.radius_mm": "unset here",
                    "materials.<wet_enamel>.type": "", "materials.<wet_enamel>.enamel_ior": "index"}
