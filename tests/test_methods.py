"""Every registered method through the `Method` contract on a tiny base and dataset, a method defined in a plugin
module through the CLI, and the bench composing methods only through METHODS."""
import contextlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ppsmm.bases import LocalBase
from ppsmm.bench.config import BenchConfig, diagnostic_owner, run_owner, velocity_field_owner
from ppsmm.data import load_dataset
from ppsmm.methods import Method, RunContext, load_method_policy, train_run
from ppsmm.methods.common import create_method
from ppsmm.methods.run_record import stage_done
from ppsmm.policies import BaseAlone, ChunkPolicy
from ppsmm.registry import METHODS
from ppsmm.specs import SpecError
from ppsmm.training import TrainConfig

TINY = TrainConfig(steps=2, batch_size=4, warmup=1, checkpoint_every=1, log_every=1, bf16=False, seed=3)
PLUGINS = Path(__file__).parent / "plugins"
# DSRL's base rollouts cut to 16 steps (full episodes were 5 of its 8 s here); other methods at their defaults.
TINY_METHOD = {"dsrl": {"task_overrides": {"max_steps": 16}}}


@pytest.fixture(scope="module")
def tiny(tiny_base, phone_demos):
    return LocalBase(tiny_base), load_dataset(phone_demos)


def trained_actions(tiny, run_dir: Path, name: str) -> tuple[np.ndarray, Method]:
    """Train `name` for TINY's steps into `run_dir`, load it back and act on 3 demo frames from fixed noise."""
    base, data = tiny
    train_run(name, RunContext("phone", data, base, run_dir, TINY), {"instruction": data.instruction},
              method=create_method(name, TINY_METHOD.get(name)))
    method = METHODS.get(name)()
    policy = load_method_policy(method, run_dir, base, data.instruction, steering_strength=0.4)
    assert isinstance(policy, ChunkPolicy)
    spec = base.action_spec
    noise = torch.randn(3, spec.horizon, spec.dim, generator=torch.Generator().manual_seed(0))
    first = policy.act(data.observation(np.arange(3)), noise)
    assert np.array_equal(first, policy.act(data.observation(np.arange(3)), noise.clone()))
    return first, method


@pytest.mark.parametrize("name", METHODS.names())
def test_every_method_trains_saves_loads_and_acts_deterministically(tiny, tmp_path, name):
    base, _ = tiny
    actions, method = trained_actions(tiny, tmp_path / "a", name)
    spec = base.action_spec
    assert actions.shape == (3, spec.horizon, spec.dim) and actions.dtype == np.float32 and np.isfinite(actions).all()
    again, _ = trained_actions(tiny, tmp_path / "b", name)  # the same seed: the same weights, the same chunk
    assert np.array_equal(actions, again)
    counts = method.trainable_parameters(tmp_path / "a")
    if method.needs_training:
        assert counts and all(c > 0 for c in counts.values()), counts
    else:
        assert counts == {}
    # The stages it declares (what `ppsmm bench --status` lists) are the ones its training finished, in its run.
    assert bool(method.stages) == method.needs_training, method.stages
    assert all(stage_done(tmp_path / "a" / stage / "model") for stage in method.stages), method.stages


def test_steering_strength_reaches_only_the_methods_that_use_it(tiny, tmp_path):
    base, data = tiny
    train_run("pps", RunContext("phone", data, base, tmp_path, TINY), {"instruction": data.instruction})
    pps = METHODS.get("pps")()
    assert pps.uses_steering_strength and not METHODS.get("specialist").uses_steering_strength
    obs, noise = data.observation(np.arange(2)), torch.randn(2, base.action_spec.horizon, base.action_spec.dim)
    at_zero = load_method_policy(pps, tmp_path, base, data.instruction, steering_strength=0.0).act(obs, noise)
    assert np.array_equal(at_zero, BaseAlone(base, data.instruction).act(obs, noise))
    assert not np.array_equal(load_method_policy(pps, tmp_path, base, data.instruction, 0.8).act(obs, noise), at_zero)
    task_alone = pps.load_diagnostic("task-proxy", tmp_path, base, data.instruction).act(obs, noise)
    assert task_alone.shape == at_zero.shape and np.isfinite(task_alone).all()


def test_proxies_saved_with_another_action_normaliser_are_refused(tiny, tiny_base, tmp_path):
    base, data = tiny
    train_run("specialist", RunContext("phone", data, base, tmp_path / "run", TINY), {"instruction": data.instruction})
    other = tmp_path / "other_base"
    shutil.copytree(tiny_base, other)
    config = json.loads((other / "config.json").read_text())
    config["action_mean"][0] += 0.5  # the same weights in another action representation
    (other / "config.json").write_text(json.dumps(config))
    from ppsmm.methods.shared import load_proxy

    with pytest.raises(SpecError, match=r"\(A1\) action mean must be the base's"):
        load_proxy(tmp_path / "run" / "specialist" / "model", LocalBase(other), "specialist")
    assert load_proxy(tmp_path / "run" / "specialist" / "model", base, "specialist") is not None


class _Toy(Method):
    """A toy method of this test only."""

    def train(self, ctx: RunContext) -> None: ...

    def load(self, run_dir, base, instruction, options=None):
        return BaseAlone(base, instruction)


def test_bench_composes_methods_only_through_the_registry():
    assert run_owner("pps-no-ref") == "pps" and run_owner("task-proxy") == "pps" and run_owner("dsrl") == "dsrl"
    assert diagnostic_owner("task-proxy") == "pps" and velocity_field_owner("tuned") == "lora"
    with METHODS.temporary("toy", _Toy):
        cfg = BenchConfig(methods=("base", "toy", "pps-no-ref"), robustness=("task-proxy",))
        assert cfg.methods_to_train() == ["pps", "toy"]
    with pytest.raises(KeyError, match="did you mean 'pps'"):
        run_owner("ppz")


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(PLUGINS), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "ppsmm.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


@contextlib.contextmanager
def plugin_here(module: str, registry, name: str):
    """`--plugin module` may be given to `main` in this process: afterwards its registration (`name` in
    `registry`) and its import are undone, so no later test sees it."""
    from ppsmm import plugins

    loaded, path = list(plugins._loaded), str(PLUGINS)
    sys.path.insert(0, path)
    try:
        yield
    finally:
        registry._entries.pop(name, None)
        sys.modules.pop(module, None)
        plugins._loaded[:] = loaded
        sys.path.remove(path)


def test_a_plugin_method_is_listed_trained_and_evaluated_through_the_cli(tiny_base, phone_demos, tmp_path, capsys):
    from ppsmm.cli import main

    run = tmp_path / "run"
    with plugin_here("state_mlp_method", METHODS, "state-mlp"):  # listed and trained here, evaluated afresh
        assert main(["methods", "--plugin", "state_mlp_method"]) == 0
        assert "state-mlp " in capsys.readouterr().out
        assert main(["train", "--task", "phone", "--method", "state-mlp", "--data", str(phone_demos), "--out",
                     str(run), "--base", str(tiny_base), "--steps", "2", "--plugin", "state_mlp_method",
                     "--set", "state-mlp.hidden=16"]) == 0
    assert "state-mlp" not in METHODS
    assert (run / "mlp" / "model" / "mlp.safetensors").exists()
    assert json.loads((run / "run.json").read_text())["method_config"] == {"hidden": 16}  # the plugin's own config
    out = tmp_path / "eval.json"
    evaluated = _cli("eval", "--task", "phone", "--run", str(run), "--base", str(tiny_base), "--episodes", "1",
                     "--num-envs", "1", "--set", "max_steps=8", "--out", str(out), "--plugin", "state_mlp_method",
                     cwd=tmp_path)
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["method"] == "state-mlp" and result["episodes"] == 1


def test_the_bench_runs_a_plugin_method(tiny_base, tmp_path):
    from ppsmm.cli import main

    out = tmp_path / "bench"
    with plugin_here("state_mlp_method", METHODS, "state-mlp"):
        assert main(["bench", "--tasks", "phone", "--out", str(out), "--base", str(tiny_base), "--methods",
                     "base,state-mlp", "--robustness", "", "--demos", "2", "--episodes", "1", "--steps", "2",
                     "--num-envs", "1", "--set", "eval.max_steps=8", "--set", "state-mlp.hidden=16",
                     "--latency-chunks", "1", "--latency-batches", "1",
                     "--only", "data/,train/phone/state-mlp,eval/phone/state-mlp", "--plugin", "state_mlp_method"]) == 0
    row = json.loads((out / "summary.json").read_text())["tasks"]["phone"]["methods"]["state-mlp"]
    assert row["episodes"] == 1 and row["trainable_parameters"] > 0
    run = json.loads((out / "runs" / "phone" / "state-mlp" / "run.json").read_text())
    assert run["method_config"] == {"hidden": 16}


def test_a_plugin_task_is_listed_collected_and_evaluated_in_subprocess_environments(tiny_base, tmp_path, capsys):
    from ppsmm.cli import main
    from ppsmm.registry import TASKS

    data = tmp_path / "beacon"
    with plugin_here("beacon_task", TASKS, "beacon"):  # listing and collecting here: two interpreter starts fewer
        assert main(["tasks", "beac*", "--plugin", "beacon_task"]) == 0
        assert capsys.readouterr().out.startswith("beacon ")
        assert main(["collect", "--task", "beacon", "--episodes", "2", "--out", str(data),
                     "--plugin", "beacon_task"]) == 0
    assert "beacon" not in TASKS
    info = json.loads((data / "meta" / "info.json").read_text())
    assert "observation.state.beacon" in json.dumps(info["features"])  # the sensor the base cannot see, stored
    out = tmp_path / "eval.json"  # a fresh interpreter and two spawned workers: each must import the plugin
    evaluated = _cli("eval", "--task", "beacon", "--method", "base", "--base", str(tiny_base), "--episodes", "2",
                     "--num-envs", "2",
                     "--set", "max_steps=8", "--out", str(out), "--plugin", "beacon_task", cwd=tmp_path)
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["episodes"] == 2 and {r["outcome"] for r in result["per_episode"]} <= {"short of the pad",
                                                                                       "wrong pad", "success"}
