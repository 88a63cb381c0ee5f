"""The report's (and the README's) first table: the validated choice beside the paper's fixed protocol once the
validation protocol has rows, the fixed protocol alone before."""
from __future__ import annotations

from ppsmm.bench.report_glance import glance_table


def _r(rate: float, **extra) -> dict:
    return {"success_rate": rate, "ci95": [max(0.0, rate - 0.1), min(1.0, rate + 0.1)], "episodes": 100, **extra}


def _summary(validated: bool) -> dict:
    methods = {"base": _r(0.26), "pps": _r(0.41), "task-proxy": _r(0.46), "lora-mm": _r(0.58)}
    entry = {"methods": methods, "gamma": {"0.4": _r(0.41), "2.0": _r(0.5)}}
    if validated:
        entry["validated"] = {"validation_seed_start": 3000, "validation_episodes": 100, "methods": {
            "base": _r(0.26, steps=None, gamma=None), "pps": _r(0.7, steps=1000, gamma=2.0),
            "lora-mm": _r(0.6, steps=20000, gamma=None)}}
    return {"config": {"methods": ["base", "pps", "lora-mm", "residual"], "validation_episodes": 100},
            "steps_per_stage": 20000, "tasks": {"phone": entry}}


def test_validated_rows_lead_with_the_chosen_step_and_gamma_beside_the_fixed_protocol():
    lines = glance_table(_summary(validated=True), 0.4)
    assert lines[0] == "| method | Phone, validated | Phone, paper protocol (20k steps, gamma 0.4) |"
    rows = {line.split(" | ")[0][2:]: line for line in lines[2:]}
    assert rows["PPS"] == "| PPS | **70% [60, 80]** (1k steps, gamma 2) | 41% [31, 51] |"
    assert rows["LoRA-MM"] == "| LoRA-MM | 60% [50, 70] (20k steps) | **58% [48, 68]** |"
    assert rows["base (RGB only)"] == "| base (RGB only) | 26% [16, 36] | 26% [16, 36] |"
    assert rows["task proxy alone (diagnostic)"].startswith("| task proxy alone (diagnostic) | - | 46%")
    assert not any("best gamma" in line for line in lines)  # a gamma chosen on the evaluation seeds is no row


def test_a_method_validated_but_not_yet_chosen_is_pending():
    summary = _summary(validated=True)
    summary["tasks"]["phone"]["methods"]["residual"] = _r(0.56)
    row = next(line for line in glance_table(summary, 0.4) if line.startswith("| Residual"))
    assert row == "| Residual | pending | 56% [46, 66] |"


def test_without_validated_rows_the_fixed_protocol_has_one_column_per_task():
    lines = glance_table(_summary(validated=False), 0.4)
    assert lines[0] == "| method | Phone |"
    assert "| PPS, gamma 0.4 | 41% [31, 51] |" in lines
    assert "| PPS, best gamma of the sweep | 50% [40, 60] (gamma 2.0) |" in lines
