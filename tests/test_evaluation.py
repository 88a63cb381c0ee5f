"""Closed-loop evaluation: reproducible per seed, and a killed evaluation resumes to the uninterrupted result."""
import functools
import json

import pytest

from ppsmm.bases import LocalBase
from ppsmm.episode_log import EpisodeLog
from ppsmm.evaluation import run_episodes, summarize, wilson_interval
from ppsmm.policies import BaseAlone

SEEDS = [1000, 1001, 1002]


@pytest.fixture(scope="module")
def policy_and_env(tiny_base):
    import tasks

    make = functools.partial(tasks.make, "phone", max_steps=16)
    return BaseAlone(LocalBase(tiny_base), make().instruction), make


def test_same_seeds_give_the_same_episodes(policy_and_env):
    policy, make = policy_and_env
    first = run_episodes(make, policy, SEEDS, num_envs=2)
    assert first == run_episodes(make, policy, SEEDS, num_envs=3)  # lockstep width does not change episodes
    assert [r["seed"] for r in first] == SEEDS and all(r["steps"] <= 16 for r in first)


KEY = {"task": "phone", "method": "base"}


def test_killed_evaluation_resumes_without_repeating_episodes(policy_and_env, tmp_path):
    policy, make = policy_and_env
    straight = run_episodes(make, policy, SEEDS, num_envs=2)
    jsonl = tmp_path / "eval.jsonl"
    run_episodes(make, policy, SEEDS[:2], num_envs=2, log=EpisodeLog(jsonl, KEY))  # as if killed after two
    jsonl.write_text(jsonl.read_text() + '{"seed": 1002, "succ')  # and mid-write of the third
    resumed = run_episodes(make, policy, SEEDS, num_envs=2, log=EpisodeLog(jsonl, KEY))
    assert resumed == straight
    rows = [json.loads(line) for line in jsonl.read_text().splitlines()[1:] if line.endswith("}")]
    assert sorted(r["seed"] for r in rows) == SEEDS  # 1000 and 1001 were not rerun


def test_rows_that_fail_validation_are_never_counted(policy_and_env, tmp_path):
    policy, make = policy_and_env
    jsonl = tmp_path / "eval.jsonl"
    straight = run_episodes(make, policy, SEEDS, num_envs=2, log=EpisodeLog(jsonl, KEY))
    header, *rows = jsonl.read_text().splitlines()
    edited = json.loads(rows[0])
    edited["success"], edited["steps"] = not edited["success"], 1  # a hand-edited outcome
    no_seed = json.loads(rows[1])
    del no_seed["seed"]
    jsonl.write_text("\n".join([header, json.dumps(edited), json.dumps(no_seed), "[1, 2]", rows[2]]) + "\n")
    log = EpisodeLog(jsonl, KEY)
    assert list(log.read()) == [SEEDS[2]] and log.ignored == 3
    assert run_episodes(make, policy, SEEDS, num_envs=2, log=log) == straight  # the two bad rows were rerun


def test_rows_of_another_key_refuse_the_evaluation(policy_and_env, tmp_path):
    from ppsmm.provenance import KeyMismatch

    policy, make = policy_and_env
    jsonl = tmp_path / "eval.jsonl"
    run_episodes(make, policy, SEEDS[:1], log=EpisodeLog(jsonl, KEY))
    with pytest.raises(KeyMismatch, match=r"another configuration \(task: \"phone\" -> \"marble\"\).*--restart"):
        EpisodeLog(jsonl, {**KEY, "task": "marble"}).read()
    other = EpisodeLog(tmp_path / "other.jsonl", {**KEY, "method": "pps"})
    other.append({"seed": 1005, "success": True, "steps": 3, "outcome": "success"})
    other.close()
    jsonl.write_text(jsonl.read_text() + (tmp_path / "other.jsonl").read_text().splitlines()[1] + "\n")
    with pytest.raises(KeyMismatch, match="line 3 was written by another evaluation"):
        EpisodeLog(jsonl, KEY).read()


def test_wilson_interval_and_summary():
    lo, hi = wilson_interval(0, 100)
    assert lo == 0.0 and abs(hi - 0.037) < 1e-3  # the textbook 0/100 upper bound
    lo, hi = wilson_interval(50, 100)
    assert abs(lo - 0.404) < 1e-3 and abs(hi - 0.596) < 1e-3
    out = summarize([{"seed": 1, "success": True, "steps": 5}, {"seed": 2, "success": False, "steps": 9}], task="t")
    assert out["success_rate"] == 0.5 and out["episodes"] == 2 and out["seeds"] == [1, 2]


def test_the_paired_comparison_counts_discordant_seeds_and_gives_the_exact_mcnemar_p_value():
    from ppsmm.evaluation import paired_comparison

    def rows(wins):
        return [{"seed": 1000 + i, "success": w} for i, w in enumerate(wins)]

    # seeds 0-2 both, 3 only a, 4-7 only b, 8-9 neither: 5 discordant, the rarer side 1
    a = rows([1, 1, 1, 1, 0, 0, 0, 0, 0, 0])
    b = rows([1, 1, 1, 0, 1, 1, 1, 1, 0, 0])
    out = paired_comparison(a, b)
    assert (out["episodes"], out["both"], out["only_a"], out["only_b"], out["neither"]) == (10, 3, 1, 4, 2)
    assert abs(out["p_value"] - 2 * (1 + 5) / 32) < 1e-12  # 2 * P(X <= 1), X ~ Binomial(5, 1/2)
    assert paired_comparison(b, a)["p_value"] == out["p_value"]
    assert abs(out["p_a_better"] - 31 / 32) < 1e-12  # one-sided, a better: P(X >= 1)
    assert abs(paired_comparison(b, a)["p_a_better"] - 6 / 32) < 1e-12  # b better: P(X >= 4) = (5 + 1) / 32
    assert paired_comparison(a, a)["p_value"] == 1.0  # no discordant seed: nothing to tell them apart
    with pytest.raises(ValueError, match="same seeds; 1 differ"):
        paired_comparison(a, b[:-1])


def test_episodes_observed_at_every_step_are_the_episodes_observed_once_a_chunk(policy_and_env):
    """A frame hook makes every step observed; without one the steps inside a chunk are not (`step_unobserved`)."""
    from ppsmm.evaluation import EpisodeHooks

    policy, make = policy_and_env
    frames = []
    watched = run_episodes(make, policy, SEEDS, num_envs=2, hooks=EpisodeHooks(on_frame=lambda *a: frames.append(a)))
    assert len(frames) == sum(r["steps"] for r in watched)
    assert run_episodes(make, policy, SEEDS, num_envs=2) == watched


def test_subprocess_environments_give_the_same_episodes_as_inline_ones(policy_and_env):
    from ppsmm.evaluation import EpisodeHooks
    from ppsmm.vector_env import VectorTask

    policy, make = policy_and_env
    with VectorTask("phone", {"max_steps": 16}, num_envs=2) as pool:  # one pool for both (a start is ~4 s)
        for hooks in (EpisodeHooks(), EpisodeHooks(perturb_at=3)):
            inline = run_episodes(make, policy, SEEDS, num_envs=2, hooks=hooks)
            assert run_episodes(pool, policy, SEEDS, pool.num_envs, hooks=hooks) == inline


def test_model_card_lists_success_and_how_episodes_ended(tmp_path):
    from ppsmm.checkpoint import write_json
    from ppsmm.model_card import outcome_summary, write_card

    rows = [{"seed": 1000 + i, "success": i < 3, "steps": 40, "outcome": "success" if i < 3 else "nothing lifted"}
            for i in range(5)] + [{"seed": 1005, "success": False, "steps": 90}]
    result = summarize(rows, task="pre-block-lift-green", seed_start=1000)
    assert result["outcomes"] == {"failure": 1, "nothing lifted": 2, "success": 3}
    assert outcome_summary(result) == "success 3, nothing lifted 2, failure 1"
    write_json(tmp_path / "pretrain.json", {"command": "ppsmm pretrain-base --out w", "commit": "abc", "tasks": ["t"],
                                            "episodes_per_task": 4, "frames": 100, "steps": 10, "batch_size": 8,
                                            "train_seconds": 60.0, "final_loss": 0.5, "parameters": 4_000_000})
    write_json(tmp_path / "config.json", {"policy": {"expert": {"depth": 8, "width": 256}}})
    card = write_card(tmp_path, {"pre-block-lift-green": result}, {"batch_1": {"p50_ms": 40.0, "p99_ms": 48.0}})
    text = card.read_text()
    assert "| pre-block-lift-green | 50% | 19-81% | 6 | success 3, nothing lifted 2, failure 1 |" in text
    assert "| 1 | 40.0 | 48.0 |" in text and "4.00M parameters" in text and "8-layer, 256-wide" in text
    saved = json.loads((tmp_path / "base_eval.json").read_text())
    assert saved["success"]["pre-block-lift-green"]["success_rate"] == 0.5


def test_base_comparison_figure_reads_only_base_evaluations(tmp_path, capsys):
    from ppsmm.checkpoint import write_json
    from ppsmm.plots.bases import main as compare

    for run, k in (("a", 1), ("b", 3)):
        folder = tmp_path / run
        for task in ("phone", "pre-phone-lift-blue"):
            rows = [{"seed": 1000 + i, "success": i < k, "steps": 40} for i in range(4)]
            write_json(folder / f"{task}.json", {**summarize(rows, task=task, seed_start=1000), "method": "base"})
        write_json(folder / "pps.json", {**summarize(rows, task="phone", seed_start=1000), "method": "pps"})
        write_json(folder / "pretrain.json", {"steps": 3})
    out = tmp_path / "fig.png"
    assert compare(["--run", f"a={tmp_path / 'a'}", "--run", f"b={tmp_path / 'b'}", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "a: pre-phone-lift-blue 25%, phone 25%" in printed and "b: pre-phone-lift-blue 75%, phone 75%" in printed
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit) as bad:
        compare(["--run", "no-equals-sign", "--out", str(out)])
    assert bad.value.code == 2 and "expected NAME=PATH" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SystemExit):
        compare(["--run", f"e={empty}", "--out", str(out)])
    assert "found none" in capsys.readouterr().err


def _eval(tiny_base, out, *extra):
    from ppsmm.cli import main

    return main(["eval", "--task", "phone", "--method", "base", "--base", str(tiny_base), "--episodes", "2",
                 "--num-envs", "1", "--set", "max_steps=8", "--out", str(out), *extra])


def test_eval_into_the_same_out_with_another_key_is_refused(tiny_base, tmp_path, capsys):
    out = tmp_path / "e.json"
    assert _eval(tiny_base, out) == 0
    first = json.loads(out.read_text())
    assert first["key"]["task"] == "phone" and first["key"]["base"] == LocalBase(tiny_base).fingerprint()
    capsys.readouterr()
    for other, differs in ((["--set", "max_steps=6"], "task_overrides.max_steps: 8 -> 6"),
                           (["--gamma", "0.8"], "gamma: 0.4 -> 0.8")):
        before = (out.read_text(), out.with_suffix(".jsonl").read_text())
        assert _eval(tiny_base, out, *other) == 2
        err = capsys.readouterr().err.strip()
        assert differs in err and "--restart" in err and len(err.splitlines()) == 1
        assert (out.read_text(), out.with_suffix(".jsonl").read_text()) == before
    assert _eval(tiny_base, out, "--gamma", "0.8", "--restart") == 0
    assert json.loads(out.read_text())["key"]["gamma"] == 0.8


@pytest.mark.parametrize("bad, message", [
    (["--gamma", "inf"], "--gamma: steering strength gamma must be a finite number >= 0, got inf"),
    (["--gamma", "nan"], "--gamma: steering strength gamma must be a finite number >= 0, got nan"),
    (["--seed-start", "-5"], "--seed-start: expected an integer from 0"),
    (["--episodes", "1000000000000"], "--episodes: expected an integer from 1 to 100000"),
    (["--episodes", "0"], "--episodes: expected an integer from 1 to 100000"),
    (["--num-envs", "0"], "--num-envs: expected an integer from 1"),
])
def test_bad_eval_arguments_are_one_line_errors_before_any_file(bad, message, tmp_path, capsys):
    from ppsmm.cli import main

    out = tmp_path / "e.json"
    assert main(["eval", "--task", "phone", "--method", "base", "--base", str(tmp_path / "no-base"),
                 "--episodes", "2", "--out", str(out), *bad]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_eval_out_that_is_a_directory_is_refused_before_the_evaluation(tmp_path, capsys):
    from ppsmm.cli import main

    assert main(["eval", "--task", "phone", "--method", "base", "--base", str(tmp_path / "no-base"),
                 "--episodes", "2", "--out", str(tmp_path)]) == 2
    assert "expected a result file, got an existing directory" in capsys.readouterr().err


def test_eval_killed_with_sigkill_resumes_to_the_uninterrupted_result(tiny_base, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    assert _eval(tiny_base, tmp_path / "straight.json", "--episodes", "3") == 0
    out = tmp_path / "killed.json"
    command = [sys.executable, "-m", "ppsmm.cli", "eval", "--task", "phone", "--method", "base", "--base",
               str(tiny_base), "--episodes", "3", "--num-envs", "1", "--set", "max_steps=8", "--out", str(out)]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    jsonl, deadline = out.with_suffix(".jsonl"), time.time() + 300
    while time.time() < deadline and proc.poll() is None:  # header and the first episode written
        if jsonl.exists() and len(jsonl.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists()  # killed mid-evaluation
    assert _eval(tiny_base, out, "--episodes", "3") == 0
    straight, resumed = (json.loads(p.read_text()) for p in (tmp_path / "straight.json", out))
    assert resumed["per_episode"] == straight["per_episode"] and resumed["key"] == straight["key"]


def test_failed_eval_leaves_no_episode_log(policy_and_env, tmp_path):
    from ppsmm.evaluation import evaluate

    policy, _ = policy_and_env
    with pytest.raises(ValueError, match="no_such_option"):  # the environments cannot be built
        evaluate("phone", policy, "base", 2, 1000, tmp_path / "e.json", 0.4, num_envs=1,
                 task_overrides={"no_such_option": 1})
    assert list(tmp_path.iterdir()) == []
