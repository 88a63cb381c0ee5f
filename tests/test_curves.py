"""Training curves: `--log tensorboard` writes what TensorBoard reads back, a resumed stage's curves hold each logged
step once, logging leaves the run (its key and its weights) as it is, and `ppsmm study curves` plots a run."""
import json
import subprocess
import sys

import pytest
import torch

from ppsmm.cli import main
from ppsmm.curves import check_log, curve_opener
from ppsmm.training import TrainConfig, train

SCALARS = ["loss", "lr", "grad_norm"]
TINY = ["--steps", "4", "--set", "train.batch_size=4", "--set", "train.warmup=1", "--set", "train.log_every=2"]


def _scalars(folder) -> dict[str, list[tuple[int, float]]]:
    """tag -> (step, value) of every scalar TensorBoard's own reader finds in `folder`."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def _problem():
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)

    def loss_fn(step, g):
        x = torch.randn(16, 3, generator=g)
        return ((model(x) - x.sum(1, keepdim=True)) ** 2).mean(), {}

    return model, loss_fn


def test_a_resumed_stage_appends_its_curves_and_each_logged_step_shows_once(tmp_path):
    cfg = TrainConfig(steps=12, lr=1e-2, warmup=2, checkpoint_every=4, log_every=2, bf16=False)
    board = tmp_path / "tensorboard" / "stage"
    model, loss_fn = _problem()

    def killed_at_7(step, g):  # rows 2..6 logged, checkpoint at 4: steps 5 and 6 are redone after the resume
        if step == 7:
            raise KeyboardInterrupt
        return loss_fn(step, g)

    with pytest.raises(KeyboardInterrupt):
        train(model, killed_at_7, cfg, tmp_path / "stage", curves=curve_opener("tensorboard", board))
    model, loss_fn = _problem()
    train(model, loss_fn, cfg, tmp_path / "stage", curves=curve_opener("tensorboard", board))
    assert len(list(board.glob("events.out.tfevents.*"))) == 2  # the resumed process wrote a file of its own
    rows = [json.loads(line) for line in (tmp_path / "stage" / "losses.jsonl").read_text().splitlines()]
    scalars = _scalars(board)
    assert sorted(scalars) == sorted(SCALARS)
    for tag in SCALARS:
        assert [step for step, _ in scalars[tag]] == [2, 4, 6, 8, 10, 12]
        assert [value for _, value in scalars[tag]] == pytest.approx([row[tag] for row in rows], rel=1e-6)


def test_log_none_opens_nothing_and_an_unknown_log_names_the_choices():
    assert curve_opener("none", "unused") is None
    with pytest.raises(ValueError, match=r"--log: expected one of none, tensorboard, got 'wandb'"):
        check_log("wandb")


def test_a_bad_log_choice_is_one_line_naming_the_flag_the_value_and_the_choices(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--task", "phone", "--method", "pps", "--data", str(tmp_path), "--out", str(tmp_path / "r"),
              "--log", "wandb"])
    err = capsys.readouterr().err.strip()
    assert exit_.value.code == 2 and len(err.splitlines()) == 1
    assert "argument --log: invalid choice: 'wandb' (choose from 'none', 'tensorboard')" in err


def test_a_missing_tensorboard_package_is_one_line_naming_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # as if it were not installed: its import fails
    monkeypatch.delitem(sys.modules, "torch.utils.tensorboard", raising=False)
    with pytest.raises(ValueError, match=r"--log tensorboard: needs the tensorboard package"):
        check_log("tensorboard")


def test_the_training_core_imports_without_tensorboard():
    code = ("import sys; sys.modules['tensorboard'] = None; import ppsmm.commands.train, ppsmm.methods.shared, "
            "ppsmm.curves; assert 'torch.utils.tensorboard' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.fixture(scope="module")
def logged_run(phone_demos, tmp_path_factory):
    """A tiny Specialist run trained with `--log tensorboard`."""
    run = tmp_path_factory.mktemp("curves") / "logged"
    assert main(["train", "--task", "phone", "--method", "specialist", "--data", str(phone_demos), "--out", str(run),
                 "--log", "tensorboard", *TINY]) == 0
    return run


def test_log_tensorboard_writes_each_stage_s_curves_and_leaves_the_run_as_it_is(logged_run, phone_demos, tmp_path):
    rows = [json.loads(line) for line in (logged_run / "specialist" / "losses.jsonl").read_text().splitlines()]
    assert [row["step"] for row in rows] == [2, 4] and all(row["grad_norm"] > 0 for row in rows)
    scalars = _scalars(logged_run / "tensorboard" / "specialist")
    assert sorted(scalars) == sorted(SCALARS)
    assert [step for step, _ in scalars["loss"]] == [2, 4]
    assert [v for _, v in scalars["grad_norm"]] == pytest.approx([row["grad_norm"] for row in rows], rel=1e-6)
    plain = tmp_path / "plain"
    assert main(["train", "--task", "phone", "--method", "specialist", "--data", str(phone_demos), "--out", str(plain),
                 *TINY]) == 0
    assert not (plain / "tensorboard").exists()
    logged, unlogged = (json.loads((r / "run.json").read_text()) for r in (logged_run, plain))
    assert logged["key"] == unlogged["key"] and logged["weights"] == unlogged["weights"]
    # the same run: a rerun into the logged run's folder without --log finds it finished, not another configuration
    assert main(["train", "--task", "phone", "--method", "specialist", "--data", str(phone_demos),
                 "--out", str(logged_run), *TINY]) == 0


def test_the_curves_study_plots_a_run_and_refuses_a_folder_without_losses(logged_run, phone_demos, tmp_path, capsys):
    assert main(["study", "curves", str(logged_run)]) == 0
    figure = logged_run / "curves.png"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert capsys.readouterr().out.strip().endswith(f"figure: {figure}")
    other = tmp_path / "figs" / "c.png"
    assert main(["study", "curves", str(logged_run), "--out", str(other)]) == 0 and other.is_file()
    capsys.readouterr()
    assert main(["study", "curves", str(phone_demos)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(phone_demos) in err and "losses.jsonl" in err



def _event_stages(run) -> list[str]:
    """The stages of `run` with TensorBoard event files under `run/tensorboard/<stage>/`."""
    return sorted(p.parent.name for p in (run / "tensorboard").glob("*/events.out.tfevents.*"))


@pytest.mark.slow  # the demo's smoke preset: 2 demos, 2 steps per stage, then a full-length episode per method
def test_demo_log_tensorboard_writes_each_pps_stage_s_curves(tiny_base, tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--preset", "smoke", "--episodes", "1", "--base", str(tiny_base), "--out", str(out),
                 "--log", "tensorboard"]) == 0
    assert _event_stages(out / "runs" / "phone-pps") == ["reference", "task"]
