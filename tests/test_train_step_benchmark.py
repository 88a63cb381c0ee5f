"""The step benchmark runs on tiny settings and prints one timed row per component and setting."""
from __future__ import annotations

import pytest

from ppsmm.benchmarks import train_step


def test_fp32_only_run_prints_every_component_and_setting(capsys):
    train_step.main(["--task", "marble", "--batch", "2", "--repeats", "1", "--dtypes", "fp32"])
    lines = capsys.readouterr().out.splitlines()
    header = next(line for line in lines if line.startswith("component"))
    assert header.split()[1:] == ["before", "fp32", "after", "fp32", "frozen", "fp32", "default", "fp32"]
    rows = {line.split()[0]: [float(v) for v in line.split()[1:]] for line in lines
            if line.split() and line.split()[0] in ("pointcloud/front", "expert", "step") and "speed-up" not in line}
    assert set(rows) == {"pointcloud/front", "expert", "step"}
    assert all(len(v) == 4 and all(ms > 0 for ms in v) for v in rows.values())
    # the default proxy's cloud backbone is frozen and cached: its encoder row is the token head alone
    assert rows["pointcloud/front"][3] < rows["pointcloud/front"][2]
    assert any(line.startswith("step speed-up (fp32)") and "the default proxy" in line for line in lines)
    assert "loss after 50 steps: skipped" in lines[-1]


def test_unknown_dtype_is_refused_by_name(capsys):
    with pytest.raises(SystemExit) as exc:
        train_step.main(["--dtypes", "fp32,fp64"])
    assert exc.value.code == 2
    assert "--dtypes: expected a comma list of fp32, bf16, got 'fp32,fp64'" in capsys.readouterr().err


def test_lora_step_benchmark_times_both_conv_layouts_and_they_compute_the_same_loss(capsys):
    from ppsmm.benchmarks import lora_step

    lora_step.main(["--task", "phone", "--batch", "2", "--repeats", "1"])
    lines = capsys.readouterr().out.splitlines()
    times = {line.split()[0]: float(line.split()[-4]) for line in lines if line.endswith("ms per step")}
    assert set(times) == {"peft-conv", "merged", "frozen-encoders"} and all(ms > 0 for ms in times.values())
    assert float(lines[-1].rsplit(" ", 1)[-1]) < 1e-4  # same adapters, same function: rounding only


def test_lora_step_benchmark_refuses_a_zero_batch_by_name(capsys):
    from ppsmm.benchmarks import lora_step

    with pytest.raises(SystemExit) as exc:
        lora_step.main(["--batch", "0"])
    assert exc.value.code == 2
    assert "--batch and --repeats: expected >= 1, got 0 and 5" in capsys.readouterr().err
