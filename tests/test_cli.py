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


def test_pretrain_base_rerun_skips_finished_work_and_more_steps_re_export(tiny_base, tmp_path, monkeypatch):
    import shutil

    import ppsmm.commands.pretrain_base as pretrain_base
    from ppsmm.checkpoint import read_json

    work = tmp_path / "work"
    shutil.copytree(tiny_base.parent, work)
    args = ["pretrain-base", "--out", str(work), "--episodes-per-task", "2", "--tasks", "pre-phone-lift-blue",
            "--workers", "1"]
    real_load = pretrain_base.load_suite

    def no_load(*a, **k):
        raise AssertionError("a finished, exported base must not reload its suite")

    monkeypatch.setattr(pretrain_base, "load_suite", no_load)
    assert main([*args, "--steps", "3"]) == 0
    monkeypatch.setattr(pretrain_base, "load_suite", real_load)
    assert main([*args, "--steps", "4"]) == 0  # resumes from step 3 and exports the longer run
    assert read_json(work / "model" / "pretrain.json")["steps"] == 4
    assert read_json(work / "train" / "progress.json")["step"] == 4


def test_pretrain_base_bad_size_is_one_line_before_collection(tmp_path, capsys):
    assert main(["pretrain-base", "--out", str(tmp_path / "w"), "--width", "100"]) == 2
    err = capsys.readouterr().err
    assert "base width" in err and "multiple of 8" in err and "got 100" in err and "Traceback" not in err
    assert not (tmp_path / "w").exists()  # nothing collected


def test_pretrain_base_other_size_trains_its_own_architecture(tiny_base, tmp_path, capsys):
    import shutil

    from ppsmm.checkpoint import read_json

    work = tmp_path / "work"
    shutil.copytree(tiny_base.parent, work)
    args = ["pretrain-base", "--out", str(work), "--episodes-per-task", "2", "--tasks", "pre-phone-lift-blue",
            "--workers", "1", "--steps", "3"]
    # Same steps, other depth: the exported base is not reused, and resuming the 4-layer run is refused clearly.
    assert main([*args, "--depth", "2"]) == 2
    err = capsys.readouterr().err
    assert "another --width/--depth" in err and "Traceback" not in err
    shutil.rmtree(work / "train")
    assert main([*args, "--width", "64", "--depth", "1"]) == 0
    policy = read_json(work / "model" / "config.json")["policy"]
    assert (policy["token_dim"], policy["expert"]["width"], policy["expert"]["depth"]) == (64, 64, 1)
