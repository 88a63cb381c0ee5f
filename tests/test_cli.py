"""CLI skeleton: help, listings, one-line errors with suggestions (no tracebacks)."""
import subprocess
import sys

from ppsmm.cli import main


def test_help_lists_commands(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    for command in ("tasks", "encoders", "methods"):
        assert command in out


def test_listing_runs(capsys):
    assert main(["methods"]) == 0
    assert capsys.readouterr().out.strip() != ""


def test_unknown_command_is_one_line_with_suggestion():
    proc = subprocess.run([sys.executable, "-m", "ppsmm.cli", "taks"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "did you mean 'tasks'" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_unknown_plugin_is_one_line(capsys):
    assert main(["tasks", "--plugin", "no_such_module_xyz"]) == 2
    err = capsys.readouterr().err
    assert "no_such_module_xyz" in err and "Traceback" not in err
