"""The resumable training loop: a run interrupted mid-way and resumed ends bit-identical to an uninterrupted one."""
import pytest
import torch

from ppsmm.checkpoint import CheckpointError, load_tensors, save_tensors
from ppsmm.training import TrainConfig, train


def _problem():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    w = torch.tensor([[1.0], [-2.0], [0.5]])

    def loss_fn(step, g):
        x = torch.randn(32, 3, generator=g)
        return ((model(x) - x @ w) ** 2).mean(), {}

    return model, loss_fn


CFG = TrainConfig(steps=30, batch_size=32, lr=1e-2, warmup=5, checkpoint_every=10, log_every=5, bf16=False)


def test_loss_decreases_and_progress_is_written(tmp_path):
    model, loss_fn = _problem()
    first = loss_fn(0, torch.Generator().manual_seed(5))[0].item()
    progress = train(model, loss_fn, CFG, tmp_path)
    assert progress["step"] == 30 and progress["final_loss"] < 0.5 * first
    assert (tmp_path / "losses.jsonl").read_text().count("\n") == 6


def test_interrupted_run_resumes_to_the_same_weights(tmp_path):
    model, loss_fn = _problem()
    train(model, loss_fn, CFG, tmp_path / "straight")

    model2, loss_fn2 = _problem()

    def dying(step, g):
        if step == 17:
            raise KeyboardInterrupt  # as if killed between checkpoints 10 and 20
        return loss_fn2(step, g)

    with pytest.raises(KeyboardInterrupt):
        train(model2, dying, CFG, tmp_path / "resumed")
    model3, loss_fn3 = _problem()  # a fresh process: new model, same command
    train(model3, loss_fn3, CFG, tmp_path / "resumed")
    for a, b in zip(model.state_dict().values(), model3.state_dict().values()):
        assert torch.equal(a, b)


def test_finished_run_is_not_retrained(tmp_path):
    model, loss_fn = _problem()
    train(model, loss_fn, CFG, tmp_path)
    calls = []
    model2, _ = _problem()
    train(model2, lambda s, g: calls.append(s), CFG, tmp_path)
    assert calls == []
    assert torch.equal(model.state_dict()["0.weight"], model2.state_dict()["0.weight"])


def test_corrupted_checkpoint_is_a_clear_error(tmp_path):
    path = tmp_path / "w.safetensors"
    save_tensors(path, {"a": torch.ones(100)})
    path.write_bytes(path.read_bytes()[:50])
    with pytest.raises(CheckpointError, match="truncated or corrupted"):
        load_tensors(path)
    with pytest.raises(CheckpointError, match="not found"):
        load_tensors(tmp_path / "missing.safetensors")
