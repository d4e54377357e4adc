import json
import tomllib

import numpy as np
import pytest

from synth.core.camera import paper_view
from synth.core.errors import InputError
from synth.scene import sample_scene
from synth.scene_config import (SCENES_DIR, Choice, Normal, Uniform, builtin_scenes, draw, load_scene,
                                scene_from_dict)


def _small() -> dict:
    return tomllib.loads((SCENES_DIR / "test_small.toml").read_text())


def test_builtin_scenes_load_by_name_and_by_file():
    assert {"default", "paper_views", "test_small"} <= set(builtin_scenes())
    for name in ("default", "paper_views", "test_small"):
        assert load_scene(name).name == name
    assert load_scene(SCENES_DIR / "default.toml").tooth.fdi == 26


def test_distributions_draw_within_their_support():
    rng = np.random.default_rng(0)
    u = [draw(Uniform(uniform=(1.0, 2.0)), rng) for _ in range(200)]
    assert 1 <= min(u) and max(u) <= 2
    n = [draw(Normal(normal=(0.0, 5.0), clip=(-1.0, 1.0)), rng) for _ in range(200)]
    assert min(n) == -1.0 and max(n) == 1.0
    assert {draw(Choice(choice=[1, 2]), rng) for _ in range(50)} == {1, 2}
    assert draw(0.3, rng) == 0.3


def test_a_sample_depends_only_on_scene_seed_and_index_and_records_every_draw():
    config = load_scene("test_small")
    a = sample_scene(config, 3, with_geometry=False).params
    b = sample_scene(config, 3, with_geometry=False).params
    c = sample_scene(config, 4, with_geometry=False).params
    assert a == b and a != c
    text = json.dumps(a)  # plain JSON: every distribution replaced by its draw
    assert "uniform" not in text and "normal" not in text and "choice" not in text
    assert 2.0 <= a["light"]["offset_mm"][0] <= 4.0
    other = sample_scene(config.model_copy(update={"seed": 1}), 3, with_geometry=False).params
    assert other != a


def test_paper_views_scene_draws_both_views():
    config = load_scene("paper_views")
    views = {sample_scene(config, i, with_geometry=False).params["camera"]["view"] for i in range(12)}
    assert views == {1, 2}



def test_stage_deg_widens_view_2_only_and_is_written_only_when_set():
    base = _small()
    base["camera"].update(cone_deg=0.0, roll_deg=0.0, distance_jitter=0.0)
    paper = scene_from_dict(base)
    # the paper's turn is not written: scenes without the field dump, name and sample as before it
    assert "stage_deg" not in paper.model_dump(mode="json")["camera"]
    assert "stage_deg" not in sample_scene(paper, 0, with_geometry=False).params["camera"]
    wide_data = json.loads(json.dumps(base))
    wide_data["camera"]["stage_deg"] = 15.0
    wide = scene_from_dict(wide_data)
    assert wide.model_dump(mode="json")["camera"]["stage_deg"] == 15.0     # another dataset name
    for view in (1, 2):
        turned = [scene_from_dict({**d, "camera": {**d["camera"], "view": view}}) for d in (base, wide_data)]
        T = [np.array(sample_scene(c, 0, with_geometry=False).params["camera"]["T_cam_world"])
             for c in turned]
        assert np.allclose(T[1], paper_view(view, stage_deg=15.0 if view == 2 else 5.0))
        assert np.allclose(T[0], T[1]) == (view == 1)                      # view 1 is the same camera
    axes = np.degrees(np.arccos(paper_view(1)[2, :3] @ paper_view(2, stage_deg=15.0)[2, :3]))
    assert axes > 2.5 * np.degrees(np.arccos(paper_view(1)[2, :3] @ paper_view(2)[2, :3]))
    bad = json.loads(json.dumps(base))
    bad["camera"]["stage_deg"] = 50.0
    with pytest.raises(InputError, match=r"camera.stage_deg: Input should be less than or equal to 45"):
        scene_from_dict(bad, source="bad.toml")

def test_neighbours_sit_mesial_and_distal_with_the_gap_and_gingiva_below_the_crowns():
    data = _small()
    data["neighbours"]["gap_mm"] = 0.2
    data["neighbours"]["occlusal_offset_mm"] = 0.0
    s = sample_scene(scene_from_dict(data), 0)
    lo, hi = s.tooth.bounds
    assert set(s.neighbours) == {25, 27}
    assert s.neighbours[25].bounds[0, 1] == pytest.approx(hi[1] + 0.2)     # mesial at +Y
    assert s.neighbours[27].bounds[1, 1] == pytest.approx(lo[1] - 0.2)     # distal at -Y
    assert s.neighbours[25].bounds[1, 2] == pytest.approx(hi[2])           # occlusal level
    g = s.gingiva.vertices
    near = np.abs(g[:, 0]) < 3
    assert g[near, 2].max() < hi[2] - 2.0 and g[near, 2].min() > lo[2] - 1.0
    assert s.tooth_colors.shape == (len(s.tooth.vertices), 3)


def test_a_mesh_file_can_be_the_target_tooth(tmp_path):
    import trimesh

    trimesh.creation.icosphere(2, 4.0).export(tmp_path / "ball.ply")
    data = _small()
    data["tooth"] = {"fdi": 36, "mesh": "ball.ply", "source": None}
    data["neighbours"]["enabled"] = False
    (tmp_path / "s.toml").write_text("")
    config = scene_from_dict(data, base=tmp_path)
    s = sample_scene(config, 0)
    assert s.fdi == 36 and len(s.tooth.vertices) == 162


def test_a_folder_source_shows_individual_i_in_sample_i_cycling(tmp_path):
    import trimesh

    folder = tmp_path / "crowns"
    folder.mkdir()
    for name, radius in (("a_FDI=36.ply", 4.0), ("b_FDI=36.ply", 5.0)):
        trimesh.creation.icosphere(2, radius).export(folder / name)
    data = _small()
    data["tooth"] = {"fdi": 36, "source": "ios:crowns", "material": data["tooth"].get("material", "enamel")}
    data["neighbours"]["enabled"] = False
    config = scene_from_dict(data, base=tmp_path)
    radii = []
    for index in range(3):
        s = sample_scene(config, index)
        assert s.params["tooth"]["generated"]["seed"] == index % 2
        radii.append(float(np.linalg.norm(s.tooth.vertices, axis=1).max()))
    assert radii == pytest.approx([4.0, 5.0, 4.0], abs=1e-6)


def test_the_sss_preset_refuses_an_open_target_mesh(tmp_path):
    import trimesh

    dome = trimesh.creation.icosphere(2, 4.0)
    dome.update_faces(dome.triangles_center[:, 2] > -1.0)
    dome.remove_unreferenced_vertices()
    dome.export(tmp_path / "dome.ply")
    data = _small()
    data["preset"] = "sss"
    data["tooth"] = {"fdi": 36, "mesh": "dome.ply", "source": None}
    data["neighbours"]["enabled"] = False
    config = scene_from_dict(data, base=tmp_path)
    with pytest.raises(InputError, match=r"dome.ply\) is not watertight .* sss preset"):
        sample_scene(config, 0)


@pytest.mark.parametrize("change, message", [
    (lambda d: d["tooth"].update(material="chalk"),
     r"tooth.material: unknown material 'chalk'; defined materials: \['enamel', 'gingiva'\]"),
    (lambda d: d["materials"]["enamel"].update(enamel_roughness=-0.1),
     r"materials.enamel.enamel_roughness: value -0.1 is outside the allowed range \[0, 1\]"),
    (lambda d: d["materials"]["enamel"].update(enamel_roughness={"uniform": [-0.2, 0.3]}),
     r"enamel_roughness: value -0.2 is outside the allowed range \[0, 1\]"),
    (lambda d: d["tooth"].update(mesh="/nonexistent/tooth.ply"),
     r"tooth.mesh: mesh file '/nonexistent/tooth.ply' does not exist"),
    (lambda d: d["light"].update(colour=1.0),
     r"light.colour: unknown key 'colour'; allowed keys: ambient, ambient_sampling, beam_width_deg"),
    (lambda d: d.update(lights={}), r"lights: unknown key 'lights'; allowed keys: camera, gingiva"),
    (lambda d: d["materials"]["enamel"].update(type="porcelain"),
     r"materials.enamel: type 'porcelain' is not a material type; write type = 'wet_enamel' or 'gingiva'"),
    (lambda d: d["materials"].update(enamel={"enamel_color": [0.5, 0.5, 0.5]}),
     r"materials.enamel: a material needs type = 'wet_enamel' or 'gingiva'"),
    # a value that is no number and names no distribution: one error saying what is accepted
    (lambda d: d["light"].update(intensity={"uniforn": [1.0, 2.0]}),
     r"^bad.toml: light.intensity: expected a number or a distribution: \{uniform = \[low, high\]\}, "
     r"\{normal = \[mean, sd\], clip = \[low, high\]\} or \{choice = \[v1, v2, ...\]\} "
     r"\(got \{'uniforn': \[1.0, 2.0\]\}\)$"),
    (lambda d: d["materials"]["enamel"].update(enamel_color=["red", 0.5, 0.5]),
     r"materials.enamel.enamel_color.0: expected a number or a distribution: .* \(got 'red'\)$"),
    (lambda d: d["camera"].update(view={"uniform": [1, 2]}), r"camera.view: Input should be 1 or 2 \(got"),
    (lambda d: d["light"].update(intensity={"normal": [10.0, 1.0]}),
     r"light.intensity: a normal distribution can leave the allowed range \[0, inf\]; add clip"),
    (lambda d: d["camera"].update(view=3), r"camera.view"),
    (lambda d: d["tooth"].update(fdi=19), r"tooth.fdi: .*19.* is not a permanent tooth"),
    (lambda d: d["render"].update(spp=0), r"render.spp: Input should be greater than or equal to 1"),
    (lambda d: d["materials"]["enamel"].update(enamel_roughness={"uniform": [0.4, 0.2]}),
     r"uniform bounds \[0.4, 0.2\] are reversed"),
    (lambda d: d.update(wetness={"droplets_per_mm2": -0.5}),
     r"wetness.droplets_per_mm2: value -0.5 is outside the allowed range \[0, 20\]"),
    (lambda d: d.update(wetness={"film_thickness_mm": -0.01}),
     r"wetness.film_thickness_mm: value -0.01 is outside the allowed range \[0, 0.5\]"),
    (lambda d: d.update(wetness={"droplet_height_ratio": {"uniform": [-0.1, 0.3]}}),
     r"wetness.droplet_height_ratio: value -0.1 is outside the allowed range \[0, 1\]"),
    (lambda d: d.update(wetness={"droplet_radius_mm": [-0.1, 0.3]}),
     r"wetness.droplet_radius_mm.0: value -0.1 is outside the allowed range \[0.01, 2\]"),
    (lambda d: d.update(wetness={"droplet_radius_mm": [0.4, 0.2]}),
     r"wetness.droplet_radius_mm: .*droplet radius range \[0.4, 0.2\] is reversed"),
    (lambda d: d.update(wetness={"droplet_profile": "cone"}), r"wetness.droplet_profile: .*'cap'"),
])
def test_bad_scene_files_name_the_field_value_and_what_is_allowed(tmp_path, change, message):
    data = _small()
    change(data)
    with pytest.raises(InputError, match=message):
        scene_from_dict(data, source="bad.toml")


def test_unknown_scene_names_and_broken_toml_are_refused(tmp_path):
    with pytest.raises(InputError, match="neither a file nor a built-in scene; built-in scenes: default"):
        load_scene("nonesuch")
    (tmp_path / "x.toml").write_text("seed = [")
    with pytest.raises(InputError, match="is not valid TOML"):
        load_scene(tmp_path / "x.toml")


def test_jaw_neighbours_need_a_jaw_scan():
    data = _small()
    data["neighbours"]["kind"] = "jaw"
    with pytest.raises(InputError, match="neighbours.kind = 'jaw' needs a tooth from a jaw scan"):
        sample_scene(scene_from_dict(data), 0)


def _wet_small(**wetness) -> dict:
    data = _small()
    data["neighbours"]["enabled"] = False
    data["gingiva"]["enabled"] = False
    data["wetness"] = wetness
    return data


def test_wetness_changes_the_rendered_surface_only_and_tooth_ply_stays_the_enamel():
    dry = sample_scene(scene_from_dict(_wet_small()), 0)
    assert dry.surface is None and dry.rendered_tooth()[0] is dry.tooth
    assert "generated" not in dry.params["wetness"]
    config = scene_from_dict(_wet_small(droplets_per_mm2=0.5, film_thickness_mm=0.05))
    wet = sample_scene(config, 0)
    # the same draws before the wetness: same enamel mesh, camera and seeds
    np.testing.assert_array_equal(wet.tooth.vertices, dry.tooth.vertices)
    assert wet.params["seeds"] == dry.params["seeds"]
    mesh, colors = wet.rendered_tooth()
    assert mesh is wet.surface.mesh and len(colors) == len(mesh.vertices) > len(wet.tooth.vertices)
    record = wet.params["wetness"]["generated"]
    assert record["droplet_count"] == len(wet.surface.droplets) > 0
    assert 0.05 <= record["film_max_mm"] <= 0.05 * 5 + 1e-9
    again = sample_scene(config, 0)
    np.testing.assert_array_equal(again.surface.mesh.vertices, mesh.vertices)
    assert json.dumps(again.params) == json.dumps(wet.params)
