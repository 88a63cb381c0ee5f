"""`ppsmm bench --extra-policies`: lerobot checkpoints as rows of the bench (`ppsmm.bench.extra_policies`). Fast:
parsing and its refusals, the config file key, the plan and its stage graph, what lerobot-train's checkpoint
folder says of its training, and the report's rows, on hand-made folders and summaries. The bench run on a real
`lerobot-train` checkpoint is the slow test in tests/test_lerobot_policies.py."""
from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from ppsmm.bench import BenchConfig
from ppsmm.bench.extra_policies import extra_rows, parse_extra_policies
from ppsmm.cli import main
from ppsmm.lerobot_policy import training_record
from ppsmm.specs import SpecError

TASKS = ("marble", "phone")


def checkpoint(root: Path, step: int | None = 2) -> Path:
    """A folder laid out as lerobot-train saves `checkpoints/<step>/pretrained_model` (files lerobot's loaders
    check for, not a loadable policy), with its `training_state/` when `step` is given."""
    model = root / "000002" / "pretrained_model"
    model.mkdir(parents=True)
    (model / "config.json").write_text(json.dumps({"type": "act"}))
    (model / "model.safetensors").write_bytes(b"weights")
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        (model / name).write_text(json.dumps({"steps": []}))
    if step is not None:
        (model / "train_config.json").write_text(json.dumps({"steps": 2, "batch_size": 4,
                                                             "dataset": {"repo_id": "ppsmm/phone"}}))
        (model.parent / "training_state").mkdir()
        (model.parent / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
    return model


def test_names_map_to_every_task_or_one_and_paths_are_made_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    both = parse_extra_policies("act=lerobot:ckpt/act", TASKS)
    assert both == {t: {"act": f"lerobot:{tmp_path / 'ckpt' / 'act'}"} for t in TASKS}
    one = parse_extra_policies(["phone:act=lerobot:/a?vlm=/v", "marble:dp=lerobot:/b"], TASKS)  # a config's list
    assert one == {"phone": {"act": "lerobot:/a?vlm=/v"}, "marble": {"dp": "lerobot:/b"}}
    assert parse_extra_policies("", TASKS) == {}


@pytest.mark.parametrize("item, says", [
    ("act", "expected NAME=lerobot:PATH (every task) or TASK:NAME=lerobot:PATH, got 'act'"),
    (":act=lerobot:/a", "expected NAME=lerobot:PATH"),
    ("cube:act=lerobot:/a", "expected a task of the bench (marble, phone), got 'cube'"),
    ("act=lerobot:/a,phone:act=lerobot:/b", "expected one checkpoint per NAME and task, got 'act' twice on 'phone'"),
    ("pps=lerobot:/a", "got 'pps', a registered method"),
    ("task-proxy=lerobot:/a", "got 'task-proxy', a diagnostic of 'pps'"),
    ("a.b/c=lerobot:/a", "expected a NAME of up to 64 letters"),
    ("act=runs/act", "expected lerobot:PATH (a pretrained_model folder lerobot-train saved), got 'runs/act'"),
    ("act=lerobot:/a?device=cuda", "unknown option(s) ['device']"),
])
def test_a_malformed_or_clashing_item_is_refused_naming_it(item, says):
    with pytest.raises(SpecError) as err:
        parse_extra_policies(item, TASKS)
    assert says in str(err.value)


def test_the_config_refuses_what_the_parser_refuses():
    with pytest.raises(SpecError, match=r"extra_policies\['marble'\]: expected a task of the bench \(phone\)"):
        BenchConfig(tasks=("phone",), extra_policies={"marble": {"act": "lerobot:/a"}})
    with pytest.raises(SpecError, match=r"extra_policies\['phone'\]\['base'\]: .*got 'base', a registered method"):
        BenchConfig(tasks=("phone",), extra_policies={"phone": {"base": "lerobot:/a"}})


def test_the_flag_and_the_config_file_key_reach_the_config_and_a_missing_folder_is_refused(tmp_path, capsys):
    from ppsmm.cli import build_parser
    from ppsmm.commands.bench import build_config

    model = checkpoint(tmp_path / "act")
    args = build_parser().parse_args(["bench", "--tasks", "phone", "--out", str(tmp_path / "b"),
                                      "--extra-policies", f"act=lerobot:{model}"])
    assert build_config(args).extra_policies == {"phone": {"act": f"lerobot:{model}"}}
    assert main(["bench", "--tasks", "phone", "--out", str(tmp_path / "b"), "--status",
                 "--extra-policies", f"act=lerobot:{tmp_path / 'none'}"]) == 2
    err = capsys.readouterr().err
    assert "--extra-policies: phone:act" in err and "expected a folder saved by lerobot, got no such folder" in err
    config = tmp_path / "bench.json"
    config.write_text(json.dumps({"extra_policies": [f"phone:act=lerobot:{model}"]}))
    assert main(["bench", "--config", str(config), "--tasks", "phone", "--out", str(tmp_path / "b"),
                 "--status"]) == 2  # parsed and checked: refused only because nothing has run there yet
    assert "--status: expected a bench directory" in capsys.readouterr().err
    config.write_text(json.dumps({"extra_policies": ["pps=lerobot:/a"]}))  # the file's key is the flag's
    assert main(["bench", "--config", str(config), "--tasks", "phone", "--out", str(tmp_path / "b")]) == 2
    assert "--extra-policies: item 'pps=lerobot:/a': expected a NAME apart" in capsys.readouterr().err


def test_each_extra_policy_is_one_evaluation_after_the_main_ones_needing_nothing():
    from ppsmm.bench.plan import bench_plan
    from ppsmm.bench.stage_graph import dependencies

    cfg = BenchConfig(tasks=TASKS, methods=("base",), robustness=("base",), validation_episodes=2,
                      extra_policies={"phone": {"act": "lerobot:/a", "dp": "lerobot:/b"}})
    names = [n for n, _ in bench_plan(SimpleNamespace(cfg=cfg))]
    extra = [n for n in names if "act" in n or "dp" in n]
    assert extra == ["eval/phone/extra-act", "eval/phone/extra-dp"]  # no latency, validation or grasp stage
    assert names.index("eval/phone/base") < names.index(extra[0]) < names.index("eval/phone/base-perturbed")
    assert dependencies(names)["eval/phone/extra-act"] == []  # a Ray executor starts it at once


def test_training_is_what_lerobot_train_recorded_and_never_a_guessed_time(tmp_path):
    assert training_record(checkpoint(tmp_path / "a")) == {
        "step": 2, "steps": 2, "batch_size": 4, "dataset": "ppsmm/phone", "seconds": None}
    assert training_record(checkpoint(tmp_path / "b", step=None)) == {  # saved with save_pretrained alone
        "step": None, "steps": None, "batch_size": None, "dataset": None, "seconds": None}
    damaged = checkpoint(tmp_path / "c")
    (damaged.parent / "training_state" / "training_step.json").write_text(json.dumps({"step": "two"}))
    with pytest.raises(SpecError, match="training_step.json: expected step an integer >= 0, got 'two'"):
        training_record(damaged)


EXTERNAL = {"kind": "lerobot", "type": "act", "spec": "lerobot:/ckpt", "fingerprint": "ab" * 32,
            "trainable_parameters": 1000, "training": {"step": 2, "steps": 2, "batch_size": 4,
                                                       "dataset": "ppsmm/phone", "seconds": None}}


def test_an_extra_policys_row_says_what_it_is_and_that_its_time_is_unknown():
    from ppsmm.bench.report_sections import validated_section
    from ppsmm.bench.report_tables import external_lines, main_table

    cfg = BenchConfig(tasks=("phone",), extra_policies={"phone": {"act": "lerobot:/ckpt"}})
    result = {"success_rate": 0.5, "ci95": [0.1, 0.9], "episodes": 2, "successes": 1, "outcomes": {"success": 1},
              "external": EXTERNAL}
    rows = extra_rows(cfg, {"eval/phone/extra-act": result}, "phone")
    assert rows["act"]["train_seconds"] is None and rows["act"]["chunk_latency_ms"] is None
    entry = {"methods": rows, "validated": {"validation_episodes": 2, "validation_seed_start": 3000, "methods": {
        "act": {**{k: result[k] for k in ("success_rate", "ci95", "episodes")}, "steps": 2, "gamma": None,
                "validation_success_rate": None, "external": True}}}}
    table = "\n".join(main_table("phone", entry, (1,)))
    assert "| act (external: lerobot act) | 50% | [10, 90] | 2 | unknown (step 2) | 1,000 | - | - |" in table
    note = "\n".join(external_lines({"tasks": {"phone": entry}}))
    assert "saved at step 2 of 2, batch 4, dataset `ppsmm/phone`); training time unknown" in note
    validated = "\n".join(validated_section({"tasks": {"phone": entry}}, "pps"))
    row = "| phone | act (external: lerobot act) | 50% [10, 90] | 2 | - | not validated (one checkpoint) |"
    assert row in validated
