"""Each method owns its config (`Method.Config`): created with overrides, settable as `--set <method>.<field>`,
recorded in `run.json` and part of the run's key; the bench's keys of default configurations do not move."""
from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import pytest

from ppsmm.checkpoint import read_json
from ppsmm.cli import main
from ppsmm.methods.common import create_method
from ppsmm.registry import METHODS

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", METHODS.names())
def test_every_registered_method_has_a_frozen_config_dataclass_it_is_created_with(name):
    cls = METHODS.get(name)
    assert dataclasses.is_dataclass(cls.Config), f"{name}: Config must be a dataclass"
    assert cls.Config.__dataclass_params__.frozen, f"{name}: Config must be frozen"
    assert create_method(name).config == cls.Config()


def test_overrides_reach_nested_fields_and_unknown_keys_name_close_matches():
    assert create_method("pps", {"distill.rollouts": 3}).config.distill.rollouts == 3
    assert create_method("dsrl", {"rl.max_steps": 5}).config.rl.max_steps == 5
    assert create_method("lora-mm", {"rank": 4}).config.rank == 4
    with pytest.raises(ValueError, match=r"rankk"):
        create_method("lora-mm", {"rankk": 4})
    with pytest.raises(ValueError, match=r"pps.distill.rollouts: expected an integer from 1 to 64"):
        create_method("pps", {"distill.rollouts": 0})


def test_a_method_refuses_a_config_of_another_method():
    from ppsmm.specs import SpecError

    with pytest.raises(SpecError, match="expected a config of type PPSConfig, got LoRAMMConfig"):
        METHODS.get("pps")(METHODS.get("lora-mm").Config())


def _train(tiny_base, phone_demos, out, *extra):
    return main(["train", "--task", "phone", "--method", "pps", "--data", str(phone_demos), "--out", str(out),
                 "--base", str(tiny_base), "--steps", "1", "--set", "train.batch_size=4", "--set", "train.warmup=1",
                 *extra])


def test_a_method_config_set_on_the_command_line_is_recorded_and_keyed(tiny_base, phone_demos, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train(tiny_base, phone_demos, run, "--set", "pps.distill.rollouts=2") == 0
    info = read_json(run / "run.json")
    assert info["method_config"]["distill"]["rollouts"] == 2 and info["key"]["method_config"] == info["method_config"]
    assert _train(tiny_base, phone_demos, run, "--set", "pps.distill.rollouts=3") == 2
    assert "method_config.distill.rollouts: 2 -> 3" in capsys.readouterr().err
    assert _train(tiny_base, phone_demos, tmp_path / "bad", "--set", "distill.rollouts=2") == 2
    assert "section in" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_the_bench_keys_of_default_configurations_are_the_recorded_benchs():
    """The 136-stage bench in results/bench was keyed before methods had configs and before the validation
    protocol: the same configuration must give the same train keys, or a resumed bench would retrain everything.
    With the protocol (the default now) only the two ablations that keep no budget snapshots otherwise change:
    they keep snapshots to be validated at. The recorded bench ran on the previous default proxy (the PointNet
    point-cloud encoder): that proxy, given explicitly, keys the same; the default's object-token encoder is a new
    key on every task (the proxy config is part of every run's key)."""
    import dataclasses

    from ppsmm.bench import BenchConfig
    from ppsmm.bench.runner import Bench
    from ppsmm.fusion import DEFAULT_ENCODERS
    from ppsmm.methods.context import DEFAULT_PROXY, PRETRAINED_RGB

    recorded_proxy = dataclasses.replace(DEFAULT_PROXY, encoders=dict(DEFAULT_ENCODERS), encoder_kwargs=PRETRAINED_RGB)
    bench = Bench(BenchConfig(validation_episodes=0, proxy=recorded_proxy), Path(tempfile.mkdtemp()), None)
    validated = Bench(BenchConfig(proxy=recorded_proxy), Path(tempfile.mkdtemp()), None)
    default = Bench(BenchConfig(), Path(tempfile.mkdtemp()), None)
    for task in ("phone", "marble"):
        for method in ("pps", "specialist", "lora-mm", "dsrl", "residual", "pps-no-vel", "pps-no-tune"):
            record = json.loads((ROOT / "results" / "bench" / "stages" / f"train__{task}__{method}.json").read_text())
            assert bench.train_key(task, method) == record["key"], f"train/{task}/{method}"
            same = method not in ("pps-no-vel", "pps-no-tune")
            assert (validated.train_key(task, method) == record["key"]) == same, f"train/{task}/{method}"
            assert default.train_key(task, method) not in (record["key"], validated.train_key(task, method))


def test_the_bench_keys_of_the_default_configuration_are_the_running_benchs():
    """The bench in results/bench-running runs across sessions from a snapshot of the code; main must key its
    training stages as the snapshot did, or the bench continued from main would retrain every method."""
    from ppsmm.bench import BenchConfig
    from ppsmm.bench.runner import Bench

    bench = Bench(BenchConfig(), Path(tempfile.mkdtemp()), None)
    records = sorted((ROOT / "results" / "bench-running" / "stages").glob("train__*.json"))
    assert records, "results/bench-running holds no training record"
    for path in records:
        _, task, method = path.stem.split("__")
        assert bench.train_key(task, method) == json.loads(path.read_text())["key"], f"train/{task}/{method}"


def test_a_backbone_file_enters_the_bench_keys_only_where_one_is_named(tmp_path):
    from safetensors.torch import save_file

    from ppsmm.backbones import load_backbone
    from ppsmm.bench import BenchConfig
    from ppsmm.bench.runner import Bench
    from ppsmm.methods.context import DEFAULT_PROXY

    path = tmp_path / "front.safetensors"
    save_file(load_backbone("suite/front"), str(path))
    kwargs = {**DEFAULT_PROXY.encoder_kwargs, "rgb/front": {"backbone": str(path)}}
    mine = BenchConfig(proxy=dataclasses.replace(DEFAULT_PROXY, encoder_kwargs=kwargs))
    first = Bench(mine, tmp_path / "a", None).train_key("phone", "pps")
    save_file({k: v * 0.5 for k, v in load_backbone("suite/front").items()}, str(path))
    assert Bench(mine, tmp_path / "b", None).train_key("phone", "pps") != first


def test_a_bench_method_config_changes_only_that_methods_keys(tmp_path):
    from ppsmm.bench import BenchConfig
    from ppsmm.bench.runner import Bench

    default = Bench(BenchConfig(), tmp_path / "a", None)
    pps_config = create_method("pps", {"distill.rollouts": 2}).config
    changed = Bench(BenchConfig(method_configs={"pps": pps_config}), tmp_path / "b", None)
    assert changed.train_key("phone", "pps") != default.train_key("phone", "pps")
    assert changed.train_key("phone", "pps-no-ref") == changed.train_key("phone", "pps")  # its run is PPS's
    assert changed.train_key("phone", "specialist") == default.train_key("phone", "specialist")
    assert changed.cfg.method_config("pps-no-ref") == pps_config


def test_the_generic_plan_of_the_default_bench_names_the_recorded_benchs_stages():
    """The plan is built over TASKS x METHODS plus the methods' registered studies; for the default comparison it
    must name exactly the 136 stages recorded in results/bench (run without the validation protocol), or a resumed
    bench would redo or lose some; the protocol adds its own stages and nothing else.
    The recorded bench swept the paper's gammas; the default sweep adds gamma 2, and with it that gamma's stages."""
    from ppsmm.bench import BenchConfig
    from ppsmm.bench.config import PAPER_GAMMAS
    from ppsmm.bench.plan import bench_plan
    from ppsmm.bench.runner import Bench

    def plan(**cfg) -> list[str]:
        return [n for n, _ in bench_plan(Bench(BenchConfig(**cfg), Path(tempfile.mkdtemp()), None))]

    names = plan(validation_episodes=0, gammas=PAPER_GAMMAS)
    recorded = {p.stem.replace("__", "/") for p in (ROOT / "results" / "bench" / "stages").glob("*.json")}
    assert len(names) == len(set(names)) and set(names) == recorded
    validated = plan(gammas=PAPER_GAMMAS)
    added = set(validated) - recorded
    assert set(validated) >= recorded and all(n.startswith("validate/") or n.endswith("-validated") for n in added)
    # 8 trained methods a task: 4 steering ones x 3 steps x 5 gammas, 3 others x 3 steps, DSRL 1; and 8 choices
    assert len(added) == 2 * (4 * 15 + 3 * 3 + 1 + 8)
    default = plan()
    assert set(default) >= set(validated)
    assert {n for n in set(default) - set(validated)} == {n for n in default if "-g2@" in n or n.endswith("-g2")}
    # gamma 2's validation candidates (4 steering methods x 3 steps) and PPS's sweep evaluation at gamma 2
    assert len(set(default) - set(validated)) == 2 * (4 * 3 + 1)


def test_a_bench_of_the_base_and_another_method_plans_no_pps_stage(tmp_path):
    from ppsmm.bench.plan import bench_plan
    from ppsmm.bench.runner import Bench
    from ppsmm.cli import build_parser
    from ppsmm.commands.bench import build_config

    args = build_parser().parse_args(["bench", "--tasks", "phone", "--methods", "base,specialist",
                                      "--out", str(tmp_path)])
    names = [n for n, _ in bench_plan(Bench(build_config(args), tmp_path, None))]
    assert names and not [n for n in names if "pps" in n or "lora" in n], names
    assert "train/phone/specialist" in names and "eval/phone/base-perturbed" in names


@pytest.mark.parametrize("name", METHODS.names())
def test_a_recorded_method_config_replays_to_the_same_config(name):
    """`run.json` records `method_config` as JSON; loading the run rebuilds the method from it."""
    from ppsmm.methods.common import config_from_record
    from ppsmm.provenance import config_key

    config = create_method(name).config
    assert config_from_record(name, json.loads(json.dumps(config_key(config)))).config == config


def test_a_recorded_tuple_field_replays_as_a_tuple():
    from ppsmm.methods.common import config_from_record
    from ppsmm.provenance import config_key

    config = create_method("lora-mm", {"new_keys": ["audio/mics"]}).config
    replayed = config_from_record("lora-mm", json.loads(json.dumps(config_key(config)))).config
    assert replayed == config and replayed.new_keys == ("audio/mics",)
