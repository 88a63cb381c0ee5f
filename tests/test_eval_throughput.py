"""The evaluation throughput benchmark (`python -m ppsmm.benchmarks.eval_throughput`) on tiny settings."""
from ppsmm.bases import LocalBase
from ppsmm.benchmarks.eval_throughput import SEED_START, measure, table
from ppsmm.envs import make_task
from ppsmm.evaluation import run_episodes
from ppsmm.policies import BaseAlone


def test_the_benchmark_times_the_policy_inside_the_evaluation_and_changes_no_episode(tiny_base):
    import functools

    policy = BaseAlone(LocalBase(tiny_base, bf16=False), make_task("phone").instruction)
    row = measure("phone", policy, 2, 1, {"max_steps": 8})
    assert row["episodes"] == 2 and row["steps"] == 16 and row["policy_calls"] == 2  # one 8-step chunk each
    assert 0 < row["policy_share"] <= 1 and row["episodes_per_s"] > 0 and row["ms_per_policy_call"] > 0
    plain = run_episodes(functools.partial(make_task, "phone", max_steps=8), policy, [SEED_START, SEED_START + 1])
    assert row["successes"] == sum(r["success"] for r in plain)
    assert "| base | 1 |" in table([{"method": "base", **row}])
