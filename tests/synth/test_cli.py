import hashlib
import json
import logging
import re

import pytest
import trimesh

from synth.cli import main
from synth.generation import render_variant


def test_help_lists_the_teeth_commands(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert "teeth" in out and "info" in out


def test_a_missing_command_module_is_an_error_not_a_missing_command(monkeypatch):
    import synth.cli

    monkeypatch.setattr(synth.cli, "_COMMAND_MODULES", (*synth.cli._COMMAND_MODULES, "synth.no_such_commands"))
    with pytest.raises(ModuleNotFoundError, match="synth.no_such_commands"):
        synth.cli.build_parser()


@pytest.mark.parametrize("argv, message", [
    (["teeth", "sample", "--tooth", "99", "--out", "x"], "not a permanent tooth"),
    (["teeth", "sample", "--tooth", "26", "--n", "0", "--out", "x"], "at least 1"),
])
def test_bad_arguments_are_usage_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


def test_unknown_source_is_an_error_that_lists_the_sources(tmp_path, capsys):
    assert main(["teeth", "sample", "--tooth", "26", "--source", "cad", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "'cad' not understood" in err and "procedural" in err and "ssm:PATH" in err


def test_missing_source_path_is_named(tmp_path, capsys):
    assert main(["teeth", "sample", "--tooth", "26", "--source", f"ssm:{tmp_path}/none",
                 "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_sample_writes_meshes_with_records_and_is_deterministic(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        assert main(["teeth", "sample", "--tooth", "45", "--n", "2", "--seed", "7", "--out", str(out)]) == 0
    plys = sorted(p.name for p in a.glob("*.ply"))
    assert plys == ["45_0007.ply", "45_0008.ply"]
    for name in plys:
        data = (a / name).read_bytes()
        assert data == (b / name).read_bytes()
        record = json.loads((a / name).with_suffix(".json").read_text())
        assert record["sha256"] == hashlib.sha256(data).hexdigest()
        assert record["fdi"] == 45 and record["source"] == "procedural" and record["units"] == "mm"
        mesh = trimesh.load(a / name, process=False)
        assert len(mesh.faces) == record["n_faces"] and record["watertight"] is True
    assert (a / "45_0007.ply").read_bytes() != (a / "45_0008.ply").read_bytes()


def test_sample_refuses_a_full_folder_unless_resumed(tmp_path, capsys):
    out = tmp_path / "t"
    assert main(["teeth", "sample", "--tooth", "45", "--n", "1", "--out", str(out)]) == 0
    assert main(["teeth", "sample", "--tooth", "45", "--n", "2", "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["teeth", "sample", "--tooth", "45", "--n", "2", "--out", str(out), "--resume"]) == 0
    assert "1 already there" in capsys.readouterr().out
    assert len(list(out.glob("*.ply"))) == 2


def test_sheet_renders_a_sampled_folder(tmp_path, capsys):
    out = tmp_path / "t"
    assert main(["teeth", "sample", "--tooth", "45", "--n", "2", "--out", str(out)]) == 0
    png = tmp_path / "sheet.png"
    assert main(["teeth", "sheet", str(out), "--out", str(png), "--tile", "64"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sheet_of_an_empty_folder_says_how_to_fill_it(tmp_path, capsys):
    assert main(["teeth", "sheet", str(tmp_path), "--out", str(tmp_path / "s.png")]) == 2
    assert "teeth sample" in capsys.readouterr().err


def test_extract_from_the_real_scan_writes_tooth_and_context(vtp_scan, tmp_path, capsys):
    out = tmp_path / "new" / "t26.ply"  # its folder is made, as generate and teeth sample make theirs
    assert main(["teeth", "extract", str(vtp_scan), "--fdi", "26", "--out", str(out), "--context"]) == 0
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["fdi"] == 26
    assert (out.parent / "t26_gingiva.ply").exists()
    assert list(out.parent.glob("t26_neighbour_*.ply"))


def test_extract_of_an_absent_tooth_lists_the_present_ones(vtp_scan, tmp_path, capsys):
    assert main(["teeth", "extract", str(vtp_scan), "--fdi", "36", "--out", str(tmp_path / "x.ply")]) == 2
    assert "36" in capsys.readouterr().err


def test_info_reports_versions(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "mitsuba" in out and "libLLVM" in out
    # the variant it names is the one rendering uses here
    assert re.search(rf"Mitsuba variant +{re.escape(render_variant())} ", out)


def test_an_open_crown_is_refused_where_a_closed_one_is_required(tmp_path, capsys):
    # an open tooth file (a dome without its base), read with capping off
    dome = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    dome.update_faces(dome.triangles_center[:, 2] > -1.0)
    dome.remove_unreferenced_vertices()
    folder = tmp_path / "teeth"
    folder.mkdir()
    dome.export(folder / "tooth26.ply")
    from synth.core.errors import InputError
    from synth.teeth.base import require_watertight
    from synth.teeth.files import IOSSource

    tooth = IOSSource(folder / "tooth26.ply", cap=False).sample(26, 0)
    with pytest.raises(InputError, match=r"tooth26.ply is not watertight \(\d+ open edges\); the sss"):
        require_watertight(tooth.mesh, what=tooth.params["file"], why="the sss preset needs it")
    require_watertight(trimesh.creation.box(), what="box", why="-")  # closed: no error
    # the CLI: capping closes it, so the flag passes; the error names the file when it cannot
    assert main(["teeth", "sample", "--tooth", "26", "--source", f"ios:{folder / 'tooth26.ply'}",
                 "--out", str(tmp_path / "o"), "--require-watertight"]) == 0


@pytest.mark.parametrize("argv, message", [
    (["highlight", "score", "{dataset}", "--method", "none", "--out", "{file}"], "is a file; give a folder"),
    (["highlight", "score", "{file}", "--method", "none"], "no manifest.jsonl"),
    (["reconstruct", "{file}", "--ssm", "{file}", "--out", "{tmp}/p.ply"], "SAMPLE {file} is not a folder"),
    (["reconstruct", "{dataset}/samples/000000", "--ssm", "{file}", "--out", "{tmp}/p.ply"],
     "is not a toothbench SSM file"),
    (["ssm", "build", "--tooth", "26", "--library", "procedural:6", "--out", "{file}/x.npz"],
     "cannot be a folder, a part of it is a file"),
    (["ssm", "info", "{file}"], "is not a toothbench SSM file"),
    (["suite", "{file}", "--out", "{tmp}/run"], "is not valid TOML"),
    (["generate", "{file}", "--out", "{tmp}/ds", "--n", "1"], "is not valid TOML"),
    (["teeth", "sheet", "{file}", "--out", "{tmp}/s.png"], "is not a folder of .ply files"),
    (["evaluate", "{file}", "{file}"], "could not be read as a mesh or point cloud"),
    (["verify", "{file}"], "is not a folder"),
    (["compare", "{file}", "{file}"], "has no metric column"),
])
def test_a_file_where_a_folder_or_format_is_expected_is_one_line_and_exit_2(tiny_dataset, tmp_path, capsys,
                                                                            argv, message):
    (tmp_path / "afile").write_text("garbage = \n")
    values = {"file": str(tmp_path / "afile"), "tmp": str(tmp_path), "dataset": str(tiny_dataset)}
    assert main([part.format(**values) for part in argv]) == 2
    err = capsys.readouterr().err
    assert message.format(**values) in err and "Traceback" not in err
    assert err.strip().count("\n") == 0 or err.count("error:") == 1


def test_fork_pool_workers_still_die_on_sigterm_under_the_command_lines_handler():
    # Pool.terminate sends SIGTERM; a worker that inherited the command line's Python-level handler
    # could miss it while blocking on its queue and hang the pool (seen in `ssm build`)
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent("""
        import multiprocessing as mp, signal
        from synth import cli
        signal.signal(signal.SIGTERM, cli._on_sigterm)
        for _ in range(20):
            with mp.get_context("fork").Pool(2) as pool:
                pool.map(abs, range(4))
        print("ok")
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-1000:]


def test_a_sigterm_during_the_childs_at_fork_handlers_still_ends_the_child():
    # the race behind a hang of the pool above (1 in 30 runs of it on a loaded machine): Pool.terminate's
    # SIGTERM reached a worker while it still ran the at-fork handlers registered before the command
    # line's (threading's), where the Python handler's exception is printed and dropped, so the worker
    # lived on. Made certain here: an at-fork handler registered before synth.cli is imported sends the
    # child SIGTERM at that moment; the child must die of it, not go on to exit 0
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent("""
        import os, signal, sys
        os.register_at_fork(after_in_child=lambda: os.kill(os.getpid(), signal.SIGTERM))
        from synth import cli
        signal.signal(signal.SIGTERM, cli._on_sigterm)
        pid = os.fork()
        if pid == 0:
            os._exit(0)                      # reached only if the SIGTERM was lost
        _, status = os.waitpid(pid, 0)
        print(os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGTERM,
              signal.getsignal(signal.SIGTERM) is cli._on_sigterm,
              signal.SIGTERM in signal.pthread_sigmask(signal.SIG_BLOCK, set()))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    # the child died of the signal; the parent keeps its handler and its signal mask
    assert done.returncode == 0 and done.stdout.split() == ["True", "True", "False"], done.stderr[-1000:]
    assert "Terminated" not in done.stderr


def test_a_closed_output_pipe_ends_quietly_without_a_traceback():
    import subprocess
    import sys

    # the reader is gone before the command writes (as `toothbench ... | head` once head exits)
    process = subprocess.Popen([sys.executable, "-c", "import sys; from synth.cli import main; "
                                "sys.exit(main(['scenes']))"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    process.stdout.close()
    err = process.stderr.read().decode()
    assert process.wait(timeout=60) == 141, err
    assert "Traceback" not in err and "BrokenPipeError" not in err


def test_quiet_hides_bars_and_notes_and_verbose_adds_step_detail_in_either_place(tmp_path, capsys):
    base = ["teeth", "sample", "--tooth", "26", "--n", "1", "--seed", "3"]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    plain = capsys.readouterr()
    assert "teeth (procedural)" in plain.err and "debug" not in plain.err  # the bar, no detail
    assert main(["-q", *base, "--out", str(tmp_path / "b")]) == 0
    quiet = capsys.readouterr()
    assert quiet.err == "" and "wrote 1 teeth" in quiet.out  # results stay on stdout
    for argv in (["-v", *base, "--out", str(tmp_path / "c")], [*base, "--out", str(tmp_path / "d"), "-v"]):
        assert main(argv) == 0
        err = capsys.readouterr().err
        assert re.search(r"toothbench teeth: debug: tooth 26 seed 3: \d+ vertices, \d+ faces in [\d.]+ s",
                         err)
    # the level is restored after each run: library use sees Python's default again
    assert logging.getLogger("toothbench").level == logging.NOTSET
    assert (tmp_path / "a" / "26_0003.ply").read_bytes() == (tmp_path / "b" / "26_0003.ply").read_bytes()


def test_quiet_silences_warnings_but_never_errors(tmp_path, capsys):
    # two meshes far apart scored without alignment: evaluate warns that they do not overlap
    trimesh.creation.icosphere(radius=5.0).export(tmp_path / "gt.ply")
    trimesh.creation.icosphere(radius=5.0).apply_translation((100, 0, 0)).export(tmp_path / "pred.ply")
    argv = ["evaluate", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"), "--no-align", "--json",
            "--n-samples", "2000"]
    assert main(argv) == 0
    assert re.search(r"^toothbench evaluate: warning: .*overlap", capsys.readouterr().err, re.M)
    assert main(["-q", *argv]) == 0
    assert capsys.readouterr().err == ""
    assert main(["-q", "teeth", "sample", "--tooth", "26", "--source", "cad", "--out", str(tmp_path)]) == 2
    assert "'cad' not understood" in capsys.readouterr().err
