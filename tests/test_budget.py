"""The budget axis and the paper's protocol: the bench's defaults, runs that keep snapshots at chosen steps and
load them through the `Method` contract, and the run key that keeps per-stage learning rates apart."""
import numpy as np
import pytest
import torch

from ppsmm.bases import LocalBase
from ppsmm.bench.config import BUDGET_METHODS, BenchConfig
from ppsmm.checkpoint import CheckpointError
from ppsmm.data import load_dataset
from ppsmm.methods import LoadOptions, RunContext, load_method_policy, train_run
from ppsmm.methods.pps.config import PPSConfig
from ppsmm.registry import METHODS
from ppsmm.specs import SpecError
from ppsmm.training import TrainConfig

SNAPSHOT = TrainConfig(steps=2, batch_size=4, warmup=1, checkpoint_every=2, log_every=1, bf16=False,
                       snapshot_steps=(1,))


def test_bench_defaults_are_the_papers_protocol():
    cfg = BenchConfig()
    assert (cfg.demos, cfg.episodes, cfg.seed_start) == (50, 100, 1000)
    assert (cfg.train.steps, cfg.train.batch_size, cfg.train.lr) == (20000, 64, 3e-4)
    assert cfg.train.stage_lr == {"task": 9e-4}
    assert cfg.budget_points() == (1000, 5000, 20000)
    assert cfg.budget_labels() == list(BUDGET_METHODS)
    for method in ("pps", "pps-no-ref", "specialist", "lora-mm", "residual"):  # pps-no-ref: PPS's run
        assert cfg.run_train(method).snapshot_steps == (1000, 5000), method
    assert cfg.run_train("dsrl") == cfg.train  # keeps no snapshots
    for method in ("pps-no-vel", "pps-no-tune"):  # off the budget axis: snapshots for the validation protocol only
        assert cfg.run_train(method).snapshot_steps == (1000, 5000), method
        assert BenchConfig(validation_episodes=0).run_train(method) == cfg.train, method
    short = BenchConfig(train=TrainConfig(steps=3000))
    assert short.budget_points() == (1000, 3000) and short.run_train("pps").snapshot_steps == (1000,)
    unbudgeted = BenchConfig(budget_steps=(), validation_episodes=0)
    assert unbudgeted.budget_labels() == [] and unbudgeted.run_train("pps") == cfg.train
    with pytest.raises(SpecError, match=r"budget_methods: expected methods that load training snapshots .*'dsrl'"):
        BenchConfig(budget_methods=("dsrl",)).budget_labels()
    with pytest.raises(SpecError, match=r"budget_steps: expected integers >= 1, got \(0,\)"):
        BenchConfig(budget_steps=(0,)).budget_points()


def test_bench_command_defaults_follow_the_config():
    from ppsmm.cli import build_parser
    from ppsmm.commands.bench import build_config

    args = build_parser().parse_args(["bench", "--tasks", "phone", "--out", "x"])
    cfg = build_config(args)
    assert cfg.train == BenchConfig().train and cfg.budget_points() == (1000, 5000, 20000)
    args = build_parser().parse_args(["bench", "--tasks", "phone", "--out", "x", "--steps", "10", "--budget-steps",
                                      "2,50", "--set", "train.stage_lr.task=1e-3"])
    cfg = build_config(args)
    assert cfg.budget_points() == (2, 10) and cfg.train.stage_lr == {"task": 1e-3}


@pytest.fixture(scope="module")
def tiny(tiny_base, phone_demos):
    return LocalBase(tiny_base), load_dataset(phone_demos)


def _act(policy, data) -> np.ndarray:
    spec = policy.action_spec
    noise = torch.randn(3, spec.horizon, spec.dim, generator=torch.Generator().manual_seed(0))
    return policy.act(data.observation(np.arange(3)), noise)


@pytest.mark.parametrize("name", [m for m in METHODS.names() if METHODS.get(m).loads_snapshots
                                  and METHODS.get(m).shares_run_with is None])
def test_a_method_loads_its_snapshot_through_the_contract(tiny, tmp_path, name):
    base, data = tiny
    train_run(name, RunContext("phone", data, base, tmp_path, SNAPSHOT), {"instruction": data.instruction})
    method = METHODS.get(name)()
    assert method.snapshot_steps(tmp_path) == [1]
    final = _act(load_method_policy(method, tmp_path, base, data.instruction, 0.4), data)
    early = _act(load_method_policy(method, tmp_path, base, data.instruction, 0.4, checkpoint=1), data)
    assert not np.array_equal(final, early)  # one step less of the last stage is another policy
    with pytest.raises(CheckpointError, match=r"snapshot of step 2: expected one of \[1\]"):
        load_method_policy(method, tmp_path, base, data.instruction, 0.4, checkpoint=2)


def test_pps_at_a_snapshot_is_the_final_reference_plus_the_task_proxy_then(tiny, tmp_path):
    from ppsmm.methods.pps.method import TASK_PROXY, TASK_STAGE
    from ppsmm.methods.shared import load_proxy
    from ppsmm.train_checkpoint import load_snapshot

    base, data = tiny
    train_run("pps", RunContext("phone", data, base, tmp_path, SNAPSHOT), {"instruction": data.instruction})
    pps = METHODS.get("pps")()
    early = pps.load(tmp_path, base, data.instruction, LoadOptions(checkpoint=1))
    final = pps.load(tmp_path, base, data.instruction)
    reference_final = final.reference.state_dict()
    assert all(torch.equal(v, reference_final[k]) for k, v in early.reference.state_dict().items())
    task_at_1 = load_snapshot(load_proxy(tmp_path / TASK_STAGE / "model", base, "t"), tmp_path / TASK_STAGE, 1)
    assert all(torch.equal(v, task_at_1.state_dict()[k]) for k, v in early.task_proxy.state_dict().items())
    assert any(not torch.equal(v, final.task_proxy.state_dict()[k]) for k, v in early.task_proxy.state_dict().items())
    alone = pps.load_diagnostic(TASK_PROXY, tmp_path, base, data.instruction, LoadOptions(checkpoint=1))
    assert all(torch.equal(v, task_at_1.state_dict()[k]) for k, v in alone.policy.state_dict().items())


def test_a_method_without_snapshots_refuses_a_checkpoint(tiny, tmp_path):
    base, data = tiny
    with pytest.raises(SpecError, match=r"checkpoint: DSRL loads only its final weights .*got checkpoint=1"):
        load_method_policy(METHODS.get("dsrl")(), tmp_path, base, data.instruction, 0.4, checkpoint=1)


def test_the_run_key_holds_stage_lr(tiny, tmp_path):
    """A run trained with one stage lr is never resumed with another."""
    from ppsmm.provenance import KeyMismatch
    from ppsmm.methods.run_record import check_run_dir, start_run, train_key

    base, data = tiny

    def ctx(stage_lr):
        return RunContext("phone", data, base, tmp_path, TrainConfig(steps=2, stage_lr=stage_lr))

    first = ctx({"task": 9e-4})
    start_run(first, train_key("pps", first, PPSConfig()), {})
    check_run_dir(tmp_path, train_key("pps", ctx({"task": 9e-4}), PPSConfig()))
    with pytest.raises(KeyMismatch, match=r"train\.stage_lr\.task: 0\.0009 -> 0\.001"):
        check_run_dir(tmp_path, train_key("pps", ctx({"task": 1e-3}), PPSConfig()))


def test_pps_no_tune_adopts_the_pps_reference_only_under_the_same_key(tiny, tmp_path, capsys):
    """The ablation's stage 1 is PPS's: copied from a finished PPS run whose key agrees (snapshot steps may differ),
    trained afresh when anything else differs, and never run against a half-copied stage."""
    import dataclasses

    from ppsmm.checkpoint import read_json
    from ppsmm.methods.common import stage_seconds
    from ppsmm.methods.run_record import adoptable, train_key

    base, data = tiny
    record = {"instruction": data.instruction}
    donor = tmp_path / "pps"
    train_run("pps", RunContext("phone", data, base, donor, SNAPSHOT), record)
    plain = dataclasses.replace(SNAPSHOT, snapshot_steps=())
    no_tune = tmp_path / "pps-no-tune"
    train_run("pps-no-tune", RunContext("phone", data, base, no_tune, plain), record, donors={"pps": donor})
    weights = "reference/model/model.safetensors"
    assert (no_tune / weights).read_bytes() == (donor / weights).read_bytes()
    assert not (no_tune / "reference" / "progress.json").exists()  # copied, not trained
    assert not (no_tune / "base_trajectories.safetensors").exists()  # nor the base rolled out for it
    assert (no_tune / "task" / "model" / "config.json").is_file()
    assert read_json(no_tune / "run.json")["adopted_stages"] == {"reference": str(donor)}
    assert stage_seconds(no_tune) >= read_json(donor / "reference/model/config.json")["meta"]["train_seconds"]
    assert "pps-no-tune/reference: adopted from pps's run" in capsys.readouterr().out

    other = RunContext("phone", data, base, tmp_path / "other", dataclasses.replace(plain, lr=1e-3))
    assert not adoptable(donor, "reference", train_key("pps-no-tune", other, PPSConfig()))  # another lr: its own stage 1
    assert not adoptable(donor, "task_missing", train_key("pps-no-tune", other, PPSConfig()))
    train_run("pps-no-tune", other, record, donors={"pps": donor})
    assert (tmp_path / "other" / "reference" / "progress.json").exists()
    assert "adopted_stages" not in read_json(tmp_path / "other" / "run.json")


def test_the_bench_keys_its_augmentation_only_when_it_is_not_the_default(tiny_base, tmp_path):
    """`--set augment.cached_views=4` retrains every proxy (another key); the default leaves the keys the bench
    gave its runs before it could change the augmentation."""
    import dataclasses

    from ppsmm.augment import DEFAULT_AUGMENTATION
    from ppsmm.bench.config import stage_key
    from ppsmm.bench.runner import Bench
    from ppsmm.cli import build_parser
    from ppsmm.commands.bench import build_config

    plain = Bench(BenchConfig(tasks=("phone",)), tmp_path, tiny_base)
    args = build_parser().parse_args(["bench", "--tasks", "phone", "--out", "x", "--set", "augment.cached_views=4"])
    cfg = build_config(args)
    assert cfg.augment == dataclasses.replace(DEFAULT_AUGMENTATION, cached_views=4)
    views = Bench(dataclasses.replace(plain.cfg, augment=cfg.augment), tmp_path, tiny_base)
    old_formula = stage_key(data=plain.data_key("phone"), method="pps", train=plain.cfg.run_train("pps"),
                            proxy=plain.cfg.proxy, base=plain.base_sha)
    assert plain.train_key("phone", "pps") == old_formula != views.train_key("phone", "pps")
