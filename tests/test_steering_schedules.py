"""Steering schedules (`ppsmm.steering.STEERING_SCHEDULES`): gamma * w(k) against hand-computed fields, the base
bit for bit wherever w(k) = 0, and every registered schedule through one parametrized check."""
from __future__ import annotations

import pytest
import torch

from ppsmm import flow
from ppsmm.steering import STEERING_SCHEDULES, parse_schedule, steer

H, A = 4, 2


def _fields():
    """Affine velocity fields whose steered sum is easy to write by hand."""
    base = lambda x, k: 0.5 * x + k[:, None, None]  # noqa: E731
    task = lambda x, k: x - 1.0  # noqa: E731
    ref = lambda x, k: 0.25 * x  # noqa: E731
    return base, task, ref


@pytest.mark.parametrize("spec, weights", [
    ("constant", {1.0: 1, 0.7: 1, 0.5: 1, 0.1: 1}),
    ("interval:0.5,1", {1.0: 1, 0.7: 1, 0.5: 1, 0.1: 0}),
    ("ramp:0.3,0.7", {1.0: 1, 0.7: 1, 0.5: 0.5, 0.1: 0}),
])
def test_the_steered_field_is_gamma_times_the_schedule_by_hand(spec, weights):
    base, task, ref = _fields()
    v = steer(base, task, ref, 0.8, spec)
    x = torch.arange(2 * H * A, dtype=torch.float32).reshape(2, H, A)
    for k, w in weights.items():
        kk = torch.full((2,), k)
        expected = base(x, kk) + 0.8 * w * (task(x, kk) - ref(x, kk))
        torch.testing.assert_close(v(x, kk), expected)


def test_outside_the_interval_the_base_runs_alone_bit_for_bit_and_no_proxy_is_called():
    base, _, ref = _fields()
    calls = []

    def task(x, k):
        calls.append(float(k[0]))
        return x - 1.0

    noise = torch.randn(3, H, A, generator=torch.Generator().manual_seed(0))
    steered = flow.sample(steer(base, task, ref, 1.0, "interval:0.5,1"), noise, 10)
    assert calls and min(calls) >= 0.5  # only the high-noise steps asked the proxies
    plain = flow.sample(base, noise, 10)
    assert not torch.equal(steered, plain)
    off = flow.sample(steer(base, task, ref, 1.0, "interval:1,1"), noise, 10)  # steers the k = 1 step only
    assert torch.equal(flow.sample(steer(base, task, ref, 0.0, "ramp:0.3,0.7"), noise, 10), plain)  # gamma 0
    assert not torch.equal(off, plain)


@pytest.mark.parametrize("name", STEERING_SCHEDULES.names())
def test_every_registered_schedule_weighs_within_zero_and_one_and_parses_by_name(name):
    schedule = parse_schedule(name)
    weights = [schedule(k / 10) for k in range(11)]
    assert all(0.0 <= w <= 1.0 for w in weights)


@pytest.mark.parametrize("spec, message", [
    ("intervall:0.5,1", "did you mean 'interval'"),
    ("interval:0.7,0.2", "expected 0 <= low <= high <= 1"),
    ("ramp:0.5,0.5", "expected low < high"),
    ("interval:a,b", "could not convert"),
    ("constant:1", "takes 1 positional argument"),
])
def test_a_bad_schedule_names_what_is_wrong(spec, message):
    with pytest.raises((ValueError, KeyError), match=message):
        parse_schedule(spec)


def test_a_steered_policy_with_a_schedule_acts_as_its_field_and_eval_records_it(tiny_base, phone_demos, tmp_path,
                                                                                 capsys):
    import json

    import numpy as np

    from ppsmm.bases import LocalBase
    from ppsmm.cli import main
    from ppsmm.data import load_dataset
    from ppsmm.methods.pps import Steered
    from ppsmm.methods.shared import build_proxy

    base, data = LocalBase(tiny_base), load_dataset(phone_demos)
    torch.manual_seed(3)
    task, ref = build_proxy(data.sensor_specs, base), build_proxy(data.sensor_specs, base)
    obs, noise = data.observation(np.arange(2)), torch.randn(2, 15, 4, generator=torch.Generator().manual_seed(1))
    never = Steered(base, data.instruction, task, ref, 1.0, schedule="interval:0,0").act(obs, noise)  # k=0 unused
    assert np.array_equal(never, Steered(base, data.instruction, task, ref, 0.0).act(obs, noise))
    assert not np.array_equal(Steered(base, data.instruction, task, ref, 1.0, schedule="interval:0.5,1").act(obs, noise),
                              never)
    run = tmp_path / "run"
    assert main(["train", "--task", "phone", "--method", "pps", "--data", str(phone_demos), "--out", str(run),
                 "--base", str(tiny_base), "--steps", "1", "--set", "train.batch_size=4"]) == 0
    out = tmp_path / "e.json"
    assert main(["eval", "--task", "phone", "--run", str(run), "--base", str(tiny_base), "--episodes", "1",
                 "--num-envs", "1", "--set", "max_steps=8", "--steering-schedule", "interval:0.5,1",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["steering_schedule"] == "interval:0.5,1" and result["key"]["steering_schedule"] == "interval:0.5,1"
    assert result["gamma"] == result["key"]["gamma"] == 0.4  # PPS records the gamma it steered with
    assert main(["eval", "--task", "phone", "--method", "base", "--episodes", "1", "--steering-schedule", "ramp",
                 "--out", str(tmp_path / "b.json")]) == 2
    assert "needs --run" in capsys.readouterr().err


def test_the_bench_keys_a_schedule_only_when_it_is_not_constant_and_only_for_steering_rows(tmp_path):
    from ppsmm.bench import BenchConfig
    from ppsmm.bench.runner import Bench

    plain = Bench(BenchConfig(), tmp_path / "a", None)
    scheduled = Bench(BenchConfig(steering_schedule="interval:0.5,1"), tmp_path / "b", None)
    assert plain.schedule_of("pps") == "constant" and scheduled.schedule_of("pps") == "interval:0.5,1"
    assert scheduled.schedule_of("pps-no-ref") == "interval:0.5,1"
    assert scheduled.schedule_of("specialist") == "constant" and scheduled.schedule_of("task-proxy") == "constant"
