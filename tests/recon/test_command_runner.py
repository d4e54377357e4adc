"""The shared runner of external programs from command templates (recon.command_runner)."""

from __future__ import annotations

import sys

import pytest

from recon.command_runner import CommandError, fill_template, parse_template, run_command, text_tail
from synth.core.errors import InputError


def test_a_template_is_split_before_its_placeholders_are_filled():
    args = parse_template("{python} run.py {in} --flag {out}", ("in", "out", "python"), what="m")
    argv = fill_template(args, {"in": "/a folder/x.png", "out": "o.png", "python": sys.executable})
    assert argv == [sys.executable, "run.py", "/a folder/x.png", "--flag", "o.png"]


@pytest.mark.parametrize("template, match", [
    ("run {picture} {out}", r"^m: unknown placeholder\(s\) \['picture'\].*known: out"),
    ("", "^m: the command is empty"),
    ("run 'unbalanced", "^m: command .* cannot be split"),
    ("run {out", "^m: bad placeholder"),
])
def test_a_bad_template_is_refused_with_the_callers_name(template, match):
    with pytest.raises(InputError, match=match):
        parse_template(template, ("out",), what="m")


def test_a_failing_program_raises_with_exit_status_stderr_and_command(tmp_path):
    script = tmp_path / "fail.py"
    script.write_text("import sys\nsys.stderr.write('x' * 3000 + 'the end')\nsys.exit(4)\n")
    with pytest.raises(CommandError, match=r"exit status 4; stderr: \.\.\.x+the end; command: ") as caught:
        run_command([sys.executable, str(script)], timeout_s=30)
    assert caught.value.returncode == 4 and caught.value.argv == [sys.executable, str(script)]
    assert caught.value.stderr.endswith("the end") and len(caught.value.stderr) == 2003


def test_a_hanging_or_missing_program_is_a_command_error(tmp_path):
    with pytest.raises(CommandError, match="timed out after 0.5 s") as caught:
        run_command([sys.executable, "-c", "import time; time.sleep(10)"], timeout_s=0.5)
    assert caught.value.returncode is None
    with pytest.raises(CommandError, match="could not start '/no/such/program'"):
        run_command(["/no/such/program"], timeout_s=5)


def test_a_program_that_succeeds_returns_its_output(tmp_path):
    done = run_command([sys.executable, "-c", "import os; print(os.getcwd(), os.environ['X'])"], timeout_s=30,
                       cwd=tmp_path, env={"X": "42"})
    assert done.stdout.split() == [str(tmp_path), "42"]
    assert text_tail("  abc  ", 2) == "...bc"
