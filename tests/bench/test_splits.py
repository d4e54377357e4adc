"""bench/splits.py: the validation splits as suites, disjoint from the test and training suites."""

from __future__ import annotations

import json

import pytest
import trimesh

from bench import splits
from bench.splits import KINDS, SPLITS, check_disjoint, main, split_suites, suite_toml, write_split
from eval.suite_config import load_suite
from synth.core.errors import InputError
from synth.teeth.files import IOSSource


def test_the_shipped_splits_share_no_seed_with_the_test_or_training_suites():
    check_disjoint()    # reads scenes/suites/paper_table3*.toml and train/suites/*.toml


def test_a_split_reusing_a_test_training_or_other_splits_seed_is_refused():
    test, training = {"procedural": {0, 1, 2}}, {"ssm": {810}}
    check_disjoint({"X": ({"procedural": (5,), "ssm": (811,)}, "")}, test=test, training=training)
    with pytest.raises(InputError, match=r"split 'X': procedural seed 2 is a test suite's seed"):
        check_disjoint({"X": ({"procedural": (2,)}, "")}, test=test, training=training)
    with pytest.raises(InputError, match=r"ssm seed 810 is a training suite's seed"):
        check_disjoint({"X": ({"ssm": ((810,), 4, (1,))}, "")}, test=test, training=training)
    with pytest.raises(InputError, match=r"split 'Y': unseen seed 7 is split 'X''s too"):
        check_disjoint({"X": ({"unseen": (7,)}, ""), "Y": ({"unseen": (6, 7)}, "")},
                       test=test, training=training)
    # the same seed number for two kinds renders two different teeth: allowed
    check_disjoint({"X": ({"procedural": (7,), "unseen": (7,)}, "")}, test=test, training=training)


def test_the_suites_render_what_the_split_lists(tmp_path):
    suites = split_suites("C")
    assert set(suites) == {"procedural", "ssm", "unseen"}
    assert suites["procedural"]["seeds"] == [750] and suites["procedural"]["individuals"] == 4
    assert "scene_overrides" not in suites["procedural"]              # the scene's procedural teeth
    assert suites["ssm"]["scene_overrides"]["tooth.source"].startswith("ssm:{shared}/data/sjtu-teeth/ssm")
    assert suites["unseen"]["seeds"] == list(range(750, 758)) and suites["unseen"]["teeth"] == [26]
    # the design split's own individuals and views
    design = split_suites("design")
    assert design["procedural"]["individuals"] == 6 and design["procedural"]["views"] == [1]
    # the written text is the suite: it reads back to the same fields and expands into its cases
    for kind, data in suites.items():
        path = tmp_path / f"{kind}.toml"
        path.write_text(suite_toml(data, header="a header\n\nline"))
        suite = load_suite(path)
        assert (suite.seeds, suite.individuals, suite.views, suite.teeth) == \
            (data["seeds"], data["individuals"], data["views"], data["teeth"])
        assert suite.scene_overrides == data.get("scene_overrides", {})
        assert [m.name for m in suite.methods] == ["mean-shape"]
        n = len(data["seeds"]) * data["individuals"] * len(data["views"]) * len(data["teeth"])
        assert n == splits._cases("C")[kind] == 16


def test_every_split_holds_known_kinds_and_counts_its_cases(tmp_path):
    for name in SPLITS:
        assert set(split_suites(name, crowns=tmp_path)) <= set(KINDS)     # each validated as a suite
    assert splits._cases("E") == {"procedural": 16, "ssm": 16, "unseen": 16, "patientlike": 16}
    assert splits._cases("PL") == {"patientlike": 24}


def test_patient_like_teeth_need_the_mirrored_crowns_folder():
    with pytest.raises(InputError, match="mirrored crowns"):
        split_suites("PL")
    with pytest.raises(InputError, match=r"split 'Z': no such validation split; expected one of design, A"):
        split_suites("Z")


def test_write_mirrors_the_patients_crowns_for_an_ios_source(tmp_path, monkeypatch):
    shared = tmp_path / "shared"
    patient = shared / "data" / "sjtu-teeth" / "crowns" / "patient0"
    patient.mkdir(parents=True)
    for fdi, x in ((16, -22.0), (35, -12.0)):
        crown = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
        crown.apply_translation([x, 0.0, -10.0])
        crown.export(patient / f"Ref_Mesh_Tag=0_FDI={fdi}.obj")
    monkeypatch.setenv("TOOTHBENCH_SHARED", str(shared))
    files = write_split("PL", tmp_path / "out")
    assert list(files) == ["patientlike"]
    suite = load_suite(files["patientlike"])
    crowns = tmp_path / "out" / "crowns"
    assert suite.scene_overrides["tooth.source"] == f"ios:{crowns.resolve()}?frame=arch"
    assert IOSSource(crowns, frame="arch").available() == (26, 45)
    mirrored = trimesh.load(crowns / "Ref_Mesh_Tag=0_FDI=26.obj", process=False, force="mesh")
    assert mirrored.centroid[0] == pytest.approx(22.0, abs=0.05)      # the 16 reflected to the left side
    assert suite.seeds == list(range(770, 776))


def test_write_without_the_shared_crowns_says_what_is_missing(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TOOTHBENCH_SHARED", str(tmp_path / "nowhere"))
    with pytest.raises(SystemExit):
        main(["write", "PL", "--out", str(tmp_path / "out")])
    assert "patient0, which is missing; set TOOTHBENCH_SHARED" in capsys.readouterr().err
    assert not (tmp_path / "out" / "suites").exists()


def test_list_as_json_gives_every_split_with_its_cases(capsys):
    assert main(["list", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    assert list(table) == list(SPLITS)
    assert table["E"]["kinds"]["patientlike"]["seeds"] == [776, 777, 778, 779]
    assert sum(table["E"]["cases"].values()) == 64


def test_render_runs_each_suite_and_lists_its_datasets(tmp_path, monkeypatch):
    calls = []

    def fake_run(command, check, cwd):
        calls.append(command)
        data = command[command.index("--data-dir") + 1]
        folder = tmp_path / "out" / data.rsplit("/", 1)[-1] / "default-t26-v1-s750-x"
        folder.mkdir(parents=True)
        (folder / "manifest.jsonl").write_text("")
        (folder.parent / "not-a-dataset").mkdir()

    monkeypatch.setattr(splits.subprocess, "run", fake_run)
    assert main(["render", "C", "--out", str(tmp_path / "out"), "--workers", "3"]) == 0
    assert [c[c.index("suite") + 1].rsplit("/", 1)[-1] for c in calls] == ["procedural.toml", "ssm.toml",
                                                                          "unseen.toml"]
    assert all(c[c.index("--workers") + 1] == "3" and "--resume" in c for c in calls)
    listing = (tmp_path / "out" / "datasets.txt").read_text().splitlines()
    assert len(listing) == 3 and all(line.startswith("--dataset ") and line.endswith("default-t26-v1-s750-x")
                                     for line in listing)


def test_render_refuses_no_workers(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["render", "C", "--out", str(tmp_path), "--workers", "0"])
    assert "--workers 0: expected at least 1" in capsys.readouterr().err



def test_write_adds_methods_and_scene_fields_checked_against_the_scene(tmp_path, capsys):
    suites = split_suites("W", methods=["two-view", "mean-shape", "two-view-relief"],
                          overrides={"camera.stage_deg": 15})
    for data in suites.values():
        assert [m["name"] for m in data["methods"]] == ["mean-shape", "two-view", "two-view-relief"]
        assert data["scene_overrides"]["camera.stage_deg"] == 15
    assert suites["ssm"]["scene_overrides"]["tooth.source"].startswith("ssm:")      # the kind's own source
    with pytest.raises(InputError, match=r"camera.stage_deg: Input should be less than or equal to 45"):
        split_suites("W", overrides={"camera.stage_deg": 90})
    with pytest.raises(InputError, match=r"camera.nope: unknown key 'nope'"):
        split_suites("W", overrides={"camera.nope": 1})
    with pytest.raises(InputError, match="each kind of a split sets its own tooth source"):
        split_suites("W", overrides={"tooth.source": "procedural"})
    # on the command line: FIELD=VALUE, the value read as TOML (else a string); nothing written on error
    assert main(["write", "W", "--out", str(tmp_path / "w"), "--method", "two-view",
                 "--set", "camera.stage_deg=25.0"]) == 0
    suite = load_suite(tmp_path / "w" / "suites" / "unseen.toml")
    assert suite.scene_overrides["camera.stage_deg"] == 25.0
    assert [m.name for m in suite.methods] == ["mean-shape", "two-view"]
    with pytest.raises(SystemExit):
        main(["write", "W", "--out", str(tmp_path / "bad"), "--set", "stage"])
    assert "--set 'stage': expected FIELD=VALUE" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_a_failed_render_says_which_suite_and_how_to_resume(tmp_path, monkeypatch, capsys):
    def failing_run(command, check, cwd):
        raise splits.subprocess.CalledProcessError(3, command)

    monkeypatch.setattr(splits.subprocess, "run", failing_run)
    assert main(["render", "D", "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "toothbench suite " in err and "procedural.toml failed (exit 3)" in err
    assert "again to resume" in err
    assert not (tmp_path / "out" / "datasets.txt").exists()
