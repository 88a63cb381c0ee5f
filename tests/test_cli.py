"""CLI skeleton: help, listings, one-line errors with suggestions (no tracebacks)."""
import subprocess
import sys

import pytest

from ppsmm.cli import main
from tests.conftest import TINY_BASE_SIZE


def test_help_lists_commands(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    for command in ("tasks", "encoders", "methods"):
        assert command in out


def test_listing_runs(capsys):
    assert main(["methods"]) == 0
    assert capsys.readouterr().out.strip() != ""


def test_suites_list_the_pretraining_suite_in_its_collection_order(capsys):
    import tasks

    assert main(["suites"]) == 0
    assert capsys.readouterr().out.split()[:3] == ["pretrain", f"{len(tasks.PRETRAIN_TASKS)}", "tasks:"]
    from ppsmm import SUITES

    assert SUITES.get("pretrain") == tuple(tasks.PRETRAIN_TASKS)


def test_pretrain_base_unknown_suite_is_one_line_before_collection(tmp_path, capsys):
    assert main(["pretrain-base", "--out", str(tmp_path / "w"), "--suite", "pretrian"]) == 2
    err = capsys.readouterr().err
    assert "unknown suite 'pretrian'" in err and "did you mean 'pretrain'" in err and "Traceback" not in err
    assert not (tmp_path / "w").exists()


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
            "--workers", "1", "--batch-size", "8", *TINY_BASE_SIZE]
    real_load = pretrain_base.load_suite

    def no_load(*a, **k):
        raise AssertionError("a finished, exported base must not reload its suite")

    monkeypatch.setattr(pretrain_base, "load_suite", no_load)
    assert main([*args, "--steps", "3"]) == 0
    monkeypatch.setattr(pretrain_base, "load_suite", real_load)
    assert main([*args, "--steps", "4"]) == 0  # resumes from step 3 and exports the longer run
    assert read_json(work / "model" / "pretrain.json")["steps"] == 4
    assert read_json(work / "train" / "progress.json")["step"] == 4


def test_pretrain_collection_in_worker_processes_writes_the_demos_collected_here(tiny_base, tmp_path):
    """`--workers 1` collects in this process (the tiny base above did); more workers spawn a pool: the same
    demos, frame for frame."""
    import numpy as np

    from ppsmm.base_pretraining import collect_suite
    from ppsmm.data import load_dataset

    collect_suite(tmp_path, ["pre-phone-lift-blue"], 2, workers=2)
    here = load_dataset(tiny_base.parent / "data" / "pre-phone-lift-blue")
    pooled = load_dataset(tmp_path / "pre-phone-lift-blue")
    np.testing.assert_array_equal(pooled.actions, here.actions)
    assert pooled.obs.keys() == here.obs.keys()
    for key in here.obs:
        np.testing.assert_array_equal(pooled.obs[key], here.obs[key], err_msg=key)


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


@pytest.mark.parametrize("body, expected", [
    ("raise RuntimeError('boom')", "--plugin 'ppsmm_test_bad_plugin' failed while being imported: RuntimeError: boom"),
    ("x = 1 / 0", "--plugin 'ppsmm_test_bad_plugin' failed while being imported: ZeroDivisionError"),
    ("import sys\nsys.exit(3)", "--plugin 'ppsmm_test_bad_plugin' called sys.exit(3) while being imported"),
    ("import no_such_dependency_xyz", "could not be imported: No module named 'no_such_dependency_xyz'"),
])
def test_plugin_that_fails_on_import_is_one_line_naming_it(body, expected, tmp_path, monkeypatch, capsys):
    (tmp_path / "ppsmm_test_bad_plugin.py").write_text(body + "\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "ppsmm_test_bad_plugin", raising=False)
    assert main(["tasks", "--plugin", "ppsmm_test_bad_plugin"]) == 2
    err = capsys.readouterr().err.strip()
    assert expected in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert main(["tasks", "--plugin", "ppsmm_test_bad_plugin", "--debug"]) == 2
    assert "Traceback" in capsys.readouterr().err  # the plugin author can still see where it failed


def test_plugins_are_found_through_the_entry_point_group(tmp_path, monkeypatch, capsys):
    """A real installed-package layout: a dist-info folder whose entry_points.txt names the plugin module (found on
    sys.path as an installed package is; in this process, its registration removed afterwards)."""
    import importlib

    from ppsmm import plugins
    from ppsmm.registry import ENCODERS

    (tmp_path / "ppsmm_test_ep_plugin.py").write_text(
        "import torch\nfrom ppsmm import ENCODERS, SensorEncoder\n\n"
        "@ENCODERS.register('entry_point_encoder')\nclass E(SensorEncoder):\n    pass\n")
    dist = tmp_path / "ppsmm_test_ep_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ppsmm-test-ep-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[ppsmm.plugins]\nmine = ppsmm_test_ep_plugin\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(plugins, "_loaded", list(plugins._loaded))
    try:
        assert main(["encoders"]) == 0
        assert "entry_point_encoder" in capsys.readouterr().out
        ENCODERS._entries.pop("entry_point_encoder")
        del sys.modules["ppsmm_test_ep_plugin"]
        (tmp_path / "ppsmm_test_ep_plugin.py").write_text("raise RuntimeError('broken install')\n")
        importlib.invalidate_caches()
        assert main(["encoders"]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err
        assert "entry point 'mine' of group 'ppsmm.plugins'" in err and "broken install" in err
    finally:
        ENCODERS._entries.pop("entry_point_encoder", None)
        sys.modules.pop("ppsmm_test_ep_plugin", None)


def test_library_code_never_imports_the_command_line():
    """commands/ only parse and print: what the bench, the model card or a user needs lives below them."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "ppsmm"
    offenders = [str(p.relative_to(root)) for p in root.rglob("*.py")
                 if p.parent.name != "commands" and p.name != "cli.py"
                 and re.search(r"^\s*(from ppsmm\.commands|import ppsmm\.commands)", p.read_text(), re.M)]
    assert offenders == []


def test_help_shows_defaults_and_documents_every_option():
    from ppsmm.cli import build_parser

    parser = build_parser()
    for command in ("eval", "train", "bench", "demo", "pretrain-base", "collect"):
        sub = parser._subparsers._group_actions[0].choices[command]
        undocumented = [a.option_strings[0] for a in sub._actions if a.option_strings and not a.help]
        assert not undocumented, (command, undocumented)
    text = parser._subparsers._group_actions[0].choices["eval"].format_help()
    assert "(default: 1000)" in text and "(default: 4)" in text


def test_every_base_option_names_the_lerobot_scheme():
    from ppsmm.cli import build_parser

    commands = build_parser()._subparsers._group_actions[0].choices
    helps = {name: a.help for name, sub in commands.items() for a in sub._actions if "--base" in a.option_strings}
    assert {"train", "eval", "bench", "demo", "serve-base"} <= set(helps)
    assert {name: h for name, h in helps.items() if "lerobot:PATH" not in h} == {}


@pytest.mark.slow  # two fresh interpreters importing peft (~11 s): a cosmetic guard, run with -m slow
def test_the_cli_silences_peft_s_transformers_future_warning():
    code = "import sys; from ppsmm.cli import _quiet_dependencies; {} import peft"
    for call, expected in (("", True), ("_quiet_dependencies();", False)):
        proc = subprocess.run([sys.executable, "-W", "default", "-c", code.format(call)], capture_output=True,
                              text=True)
        assert proc.returncode == 0 and ("FutureWarning" in proc.stderr) == expected, proc.stderr[-500:]
