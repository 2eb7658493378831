"""The output streams and the text softlab prints (issue 20, items 14 and 17): a reader that
goes away, a full or closed standard output, an ASCII terminal, names that look like markup."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from softlab.commands.ui import print_result
from softlab.protocols.runner import RunResult

from .conftest import ROOT

V = "sim://sperling-arm?clock=virtual"


def _softlab(*args: str, **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "100", **kwargs.pop("env", {})}
    return subprocess.run([sys.executable, "-m", "softlab.cli", *args], cwd=ROOT, env=env,
                          capture_output=kwargs.pop("capture_output", True), text=True,
                          timeout=60, **kwargs)


@pytest.mark.parametrize("args", [["rigs"], ["--help"]])
def test_a_reader_that_goes_away_ends_the_command_quietly_with_0(args):
    # `softlab rigs | head -1`: rich's own handler exited 1. Here the reader is gone before the
    # first byte: every write meets a broken pipe.
    r, w = os.pipe()
    os.close(r)
    try:
        done = subprocess.run([sys.executable, "-m", "softlab.cli", *args], cwd=ROOT,
                              stdout=w, stderr=subprocess.PIPE, text=True, timeout=60,
                              env={**os.environ, "COLUMNS": "100"})
    finally:
        os.close(w)
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""


def test_a_full_standard_output_is_one_line_and_exit_3(tmp_path):
    with open("/dev/full", "w") as full:
        done = _softlab("inspect", "--json", str(ROOT / "data/replays/sperling-arm-idle.h5"),
                        stdout=full, stderr=subprocess.PIPE, capture_output=False)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 3, done.stderr
    assert len(lines) == 1 and "cannot write the results to standard output" in lines[0]
    assert "No space left" in lines[0]


def test_record_json_with_standard_output_closed_is_not_ok(tmp_path):
    out = tmp_path / "c.h5"
    done = subprocess.run(
        [sys.executable, "-c", "import os, sys; os.close(1); from softlab.cli import main; "
         "sys.exit(main())", "record", "-d", V, "--duration", "0.2", "-o", str(out), "--json"],
        cwd=ROOT, stderr=subprocess.PIPE, text=True, timeout=60)
    assert done.returncode == 3, done.stderr
    assert done.stderr.strip().splitlines()[-1] == (
        "softlab: error: cannot write the results to standard output (standard output is "
        "closed): they are lost")
    assert out.exists()  # the session itself is kept


def test_an_ascii_terminal_gets_replacement_characters_not_an_internal_error(tmp_path):
    out = tmp_path / "a.h5"
    done = _softlab("record", "-d", V, "--duration", "0.2", "-o", str(out),
                    env={"PYTHONIOENCODING": "ascii"})  # its summary line has an arrow
    assert done.returncode == 0, done.stderr
    assert "internal error" not in done.stderr
    assert f"? {out}" in done.stderr


def test_file_names_that_look_like_markup_are_printed_as_they_are(cli, tmp_path):
    (tmp_path / "x[").mkdir()  # `-o 'x[/].h5'` is the file "].h5" in the folder "x["
    for name in ("x[/].h5", "b[bold]c.h5"):
        path = tmp_path / name
        result = cli("record", "-d", V, "--duration", "0.2", "-o", path)
        assert result.code == 0, result
        assert path.exists()
        assert name in result.err, result.err


def test_board_text_that_looks_like_markup_is_printed_as_it_is(capsys):
    reason = "board error 3: [/]bad [bold]argument"
    print_result(RunResult("failed", reason, 5, 0, 0), ROOT / "r[/].h5")
    err = capsys.readouterr().err
    assert reason in " ".join(err.split()) and "r[/].h5" in err


def test_a_progress_title_that_looks_like_markup_or_a_format_is_shown_as_it_is():
    import io

    from rich.console import Console

    from softlab.commands.ui import LiveDisplay
    from softlab.protocols.runner import RunState

    buffer = io.StringIO()
    console = Console(file=buffer, width=120, force_terminal=False)
    with LiveDisplay(console, 1.0, "rig [/]{task} x") as display:
        display(None, RunState(elapsed_s=0.5, samples=3))
        display.prompt("pull [/] tendon {1}")
    shown = buffer.getvalue()
    assert "rig [/]{task} x" in shown and "pull [/] tendon {1}" in shown
