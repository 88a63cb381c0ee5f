"""`--config FILE` (JSON or YAML) and `--preset NAME` on train, eval, bench and demo: the file's options are the
defaults the command line overrides, its sections `--set` items the command line's follow, and every unknown key
is a one-line error that names it."""
from __future__ import annotations

import json

import pytest

from ppsmm.checkpoint import read_json
from ppsmm.cli import _layer_config, build_parser, main


def _args(argv):
    parser = build_parser()
    _layer_config(parser, argv)
    return parser.parse_args(argv)


def test_a_yaml_file_gives_required_options_and_sections_and_the_command_line_wins(tiny_base, phone_demos,
                                                                                    tmp_path):
    config = tmp_path / "run.yaml"
    config.write_text("task: phone\nmethod: specialist\nsteps: 5\ntrain:\n  batch_size: 8\n  warmup: 1\n"
                      "proxy.expert.depth: 1\n")
    run = tmp_path / "run"
    assert main(["train", "--config", str(config), "--data", str(phone_demos), "--out", str(run),
                 "--base", str(tiny_base), "--steps", "1", "--set", "train.batch_size=4"]) == 0
    info = read_json(run / "run.json")
    assert (info["train"]["steps"], info["train"]["batch_size"], info["train"]["warmup"]) == (1, 4, 1)
    assert info["proxy"]["expert"]["depth"] == 1


def test_presets_set_a_whole_budget_and_a_file_overrides_them(tmp_path):
    assert _args(["train", "--preset", "paper", "--task", "phone", "--method", "pps", "--data", "d",
                  "--out", "o"]).steps == 20000
    smoke = _args(["train", "--preset", "smoke", "--task", "phone", "--method", "pps", "--data", "d", "--out", "o"])
    assert smoke.steps == 2 and "train.batch_size=4" in smoke.sets
    (tmp_path / "c.json").write_text(json.dumps({"steps": 7}))
    assert _args(["train", "--preset", "smoke", "--config", str(tmp_path / "c.json"), "--task", "phone",
                  "--method", "pps", "--data", "d", "--out", "o"]).steps == 7


def test_the_bench_takes_a_preset_and_file_sections_into_its_config(tmp_path):
    from ppsmm.commands.bench import build_config

    (tmp_path / "b.yaml").write_text("tasks: phone\npps:\n  distill:\n    rollouts: 2\n")
    cfg = build_config(_args(["bench", "--preset", "smoke", "--config", str(tmp_path / "b.yaml"),
                              "--out", str(tmp_path / "bench")]))
    assert cfg.tasks == ("phone",) and cfg.train.steps == 2 and cfg.episodes == 1 and cfg.robustness == ()
    assert cfg.method_configs["pps"].distill.rollouts == 2 and cfg.train.batch_size == 4


def test_eval_takes_task_options_from_a_set_mapping(tmp_path):
    (tmp_path / "e.json").write_text(json.dumps({"task": "phone", "method": "base", "episodes": 2,
                                                 "set": {"max_steps": 8}}))
    args = _args(["eval", "--config", str(tmp_path / "e.json"), "--out", str(tmp_path / "e.json.out")])
    assert args.task == "phone" and args.sets == ["max_steps=8"]


@pytest.mark.parametrize("content, name, message", [
    ('{"stepz": 3}', "c.json", r"unknown option 'stepz'; did you mean 'steps'\?"),
    ("[1, 2]", "c.json", "expected a mapping of options and config sections, got list"),
    ("{nope", "c.json", "not valid JSON"),
    ("task: [unclosed", "c.yaml", "not valid YAML"),
    ('{"trian": {"lr": 1}}', "c.json", r"--set trian.lr: expected '<section>.<key>=value' with section in"),
], ids=["unknown-option", "not-a-mapping", "bad-json", "bad-yaml", "unknown-section"])
def test_a_bad_config_file_is_one_line_naming_the_key(tmp_path, capsys, content, name, message):
    (tmp_path / name).write_text(content)
    code = main(["train", "--config", str(tmp_path / name), "--task", "phone", "--method", "pps", "--data",
                 str(tmp_path / "none"), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert __import__("re").search(message, err), err
    assert not (tmp_path / "run").exists()


def test_an_unknown_preset_and_a_missing_file_are_named(tmp_path, capsys):
    assert main(["eval", "--preset", "huge", "--task", "phone", "--method", "base", "--out", "x.json"]) == 2
    assert "--preset: expected one of paper, demo, smoke for ppsmm eval, got 'huge'" in capsys.readouterr().err
    assert main(["demo", "--config", str(tmp_path / "missing.yaml")]) == 2
    assert "expected a JSON or YAML file, got none" in capsys.readouterr().err


@pytest.mark.slow  # the demo end to end on its smoke preset: 2 demos, 2 steps, 2 full-length episodes each
def test_the_demo_runs_end_to_end_on_its_smoke_preset(tiny_base, tmp_path, capsys):
    assert main(["demo", "--preset", "smoke", "--base", str(tiny_base), "--out", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    assert "phone    base" in out and "phone    pps" in out and (tmp_path / "demo" / "demo.png").is_file()
    assert (tmp_path / "demo" / "phone-pps-episode.mp4").is_file()  # PPS's first episode, titled
    pps = json.loads((tmp_path / "demo" / "eval" / "pps.json").read_text())
    assert pps["steering_schedule"] == "constant" and pps["gamma"] == 2.0 and pps["episodes"] == 2
    recorded = json.loads((tmp_path / "demo" / "runs" / "phone-pps" / "run.json").read_text())
    assert "lowrank" in json.dumps(recorded), "the demo's stage-2 recipe is not recorded in its run"
