"""The method registry and external-command methods."""

from __future__ import annotations

import sys

import pytest

from recon import method_registry
from recon.method_registry import MethodError, MethodResult, SampleInputs, register_method
from recon.methods import CommandMethod, available_methods, get_method
from synth.core.errors import InputError


@pytest.fixture
def inputs(tmp_path):
    folder = tmp_path / "my sample"  # a space: the argument must stay whole
    folder.mkdir()
    for name in ("image.png", "camera.json", "mask.png"):
        (folder / name).write_bytes(b"x")
    return SampleInputs.from_folder(folder)


def test_a_registered_method_is_found_by_name_and_listed():
    @register_method("test-echo")
    class Echo:
        name = "test-echo"

        def __call__(self, inputs, out, *, options):
            out.write_text("ply")
            return MethodResult(timings={"all": 0.0})

    try:
        assert "test-echo" in available_methods()
        method = get_method("test-echo")
        assert isinstance(method, method_registry.Method) and method.oracle_files == ()
        with pytest.raises(InputError, match="registered twice"):
            register_method("test-echo")(lambda: None)
    finally:
        method_registry.METHOD_FACTORIES.pop("test-echo")


def test_an_unknown_method_name_says_how_to_plug_one_in():
    with pytest.raises(InputError, match="unknown method 'nonesuch'.*'command' template"):
        get_method("nonesuch")
    with pytest.raises(InputError, match="without whitespace"):
        register_method("two words")


def test_inputs_from_a_staged_folder_hold_only_the_contract_files(inputs):
    assert inputs.image.name == "image.png" and inputs.oracle == {}
    (inputs.sample / "tooth.ply").write_text("gt")
    assert set(SampleInputs.from_folder(inputs.sample).oracle) == {"tooth.ply"}


def test_command_placeholders_are_filled_per_argument_without_a_shell(inputs, tmp_path):
    method = CommandMethod("m", "{python} run.py {image} {camera} {mask} {sample} {out} {options}")
    argv = method.argv(inputs, tmp_path / "out.ply", {"a": 1})
    assert argv[0] == sys.executable and argv[2] == str(inputs.image) and " " in argv[2]
    assert argv[-1] == '{"a": 1}' and len(argv) == 8


@pytest.mark.parametrize("command, match", [
    ("run {picture} {out}", r"unknown placeholder\(s\) \['picture'\]"),
    ("", "the command is empty"),
    ("run 'unbalanced", "cannot be split"),
    ("run {out", "bad placeholder"),
])
def test_a_bad_command_template_is_refused(command, match):
    with pytest.raises(InputError, match=match):
        CommandMethod("m", command)


def test_a_command_that_fails_raises_with_its_stderr(inputs, tmp_path):
    script = tmp_path / "fail.py"
    script.write_text("import sys\nsys.stderr.write('no tooth found')\nsys.exit(4)\n")
    method = CommandMethod("m", f"{{python}} {script} {{out}}")
    with pytest.raises(MethodError, match="exit status 4.*no tooth found"):
        method(inputs, tmp_path / "out.ply", options={})


def test_a_command_that_writes_nothing_or_hangs_is_an_error(inputs, tmp_path):
    quiet = tmp_path / "quiet.py"
    quiet.write_text("pass\n")
    with pytest.raises(MethodError, match="wrote no prediction"):
        CommandMethod("m", f"{{python}} {quiet} {{out}}")(inputs, tmp_path / "out.ply", options={})
    slow = tmp_path / "slow.py"
    slow.write_text("import time\ntime.sleep(10)\n")
    with pytest.raises(MethodError, match="timed out after 0.5 s"):
        CommandMethod("m", f"{{python}} {slow}", timeout_s=0.5)(inputs, tmp_path / "o.ply", options={})
    with pytest.raises(MethodError, match="could not start"):
        CommandMethod("m", "/no/such/program {out}")(inputs, tmp_path / "o.ply", options={})


def test_a_command_gets_the_switches_and_reports_its_time(inputs, tmp_path):
    script = tmp_path / "ok.py"
    script.write_text("import os, sys\nopen(sys.argv[1], 'w').write(os.environ['TOOTHBENCH_OPTIONS'])\n")
    result = CommandMethod("m", f"{{python}} {script} {{out}}")(inputs, tmp_path / "o.ply",
                                                                 options={"no_gating": True})
    assert (tmp_path / "o.ply").read_text() == '{"no_gating": true}'
    assert result.timings["command"] > 0
