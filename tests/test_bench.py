"""`ppsmm bench` on tiny settings: every stage runs, the report has every section, a rerun reuses finished stages
and a changed setting reruns only what depends on it."""
import json
import shutil

import pytest

from ppsmm.cli import main

SECTIONS = ("## At a glance", "## Validated comparison", "## Main comparison", "## What limits PPS", "## Steering strength", "## Ablations",
            "## Training budget", "## Robustness", "## How the grasps went", "## Upper bound and first-chunk picks",
            "## Velocity alignment", "## Cost", "## Machines", "## Reproduce")


def bench_args(out, base, episodes="2"):
    return ["bench", "--tasks", "phone", "--out", str(out), "--base", str(base), "--methods", "base,pps",
            "--robustness", "base,pps,task-proxy", "--demos", "2", "--episodes", episodes, "--steps", "2",
            "--gammas", "0,0.4,1", "--set", "train.batch_size=8", "--set", "train.checkpoint_every=1",
            "--set", "eval.max_steps=10", "--alignment-frames", "4", "--held-out-demos", "1", "--latency-chunks", "1",
            "--latency-batches", "1,2", "--num-envs", "1", "--budget-steps", "1,5",  # 5: clipped to --steps
            "--validation-episodes", "2"]
# One inline environment: subprocess pools cost ~3 s to start per evaluation stage (the fixture took 51 s with two,
# 21 s with one); that subprocess environments give the inline episodes is tests/test_evaluation.py's, and the
# smoke test runs them end to end.


def stage_mtimes(out):
    return {p.name: p.stat().st_mtime_ns for p in (out / "stages").glob("*.json")}


@pytest.fixture(scope="module")
def tiny_bench(tiny_base, tmp_path_factory):
    """The bench on tiny settings, its curves logged (`--log tensorboard`; the reruns below go without it, and
    find every stage done: logging is no part of a key)."""
    out = tmp_path_factory.mktemp("bench")
    assert main([*bench_args(out, tiny_base), "--log", "tensorboard"]) == 0
    return out, tiny_base


def test_bench_writes_report_summary_and_figures(tiny_bench):
    out, _ = tiny_bench
    report = (out / "REPORT.md").read_text()
    for section in SECTIONS:
        assert section in report, section
    assert "Stages finished: " in report and "Pending" not in report and "Failed" not in report
    assert "| method | Phone, validated | Phone, paper protocol (2 steps, gamma 0.4) |" in report  # validated first
    summary = json.loads((out / "summary.json").read_text())
    phone = summary["tasks"]["phone"]
    assert set(phone["methods"]) == {"base", "pps", "task-proxy"} and summary["pending"] == [] and summary["errors"] == {}
    from ppsmm.machine import describe, host

    assert list(summary["machines"]) == [describe(host())]  # every stage ran here, and says so
    assert len(summary["stage_commits"]) == 1 and 0 < sum(summary["stage_commits"].values()) <= len(
        list((out / "stages").glob("*.json")))  # one checkout ran it; stages without a commit are not counted
    assert summary["machines"][describe(host())]["stages"] == len(list((out / "stages").glob("*.json")))
    from ppsmm.bench.stage_clock import stage_seconds  # what the bench cost, kind by kind

    records = {p.stem: json.loads(p.read_text()) for p in (out / "stages").glob("*.json")}
    here = summary["machines"][describe(host())]
    assert here["hours"] == pytest.approx(sum(stage_seconds(r) for r in records.values()) / 3600)
    assert here["kind_hours"]["train"] == pytest.approx(
        sum(stage_seconds(r) for n, r in records.items() if n.startswith("train__")) / 3600)
    assert f"| {describe(host())} | {len(records)} | {here['hours']:.1f} | " in (out / "REPORT.md").read_text()
    assert phone["train_machines"]["pps"] == [describe(host())]  # both stages' steps ran here
    assert f"Trained on: phone: PPS on {describe(host())}." in report
    for method, row in phone["methods"].items():
        if method == "task-proxy":  # a diagnostic evaluation: no latency stage of its own
            continue
        assert row["episodes"] == 2 and 0 <= row["ci95"][0] <= row["success_rate"] <= row["ci95"][1] <= 1
        assert set(row["chunk_latency_ms"]) == {"batch_1", "batch_2"}
    assert phone["methods"]["pps"]["train_seconds"] > 0 and phone["methods"]["pps"]["trainable_parameters"] > 0
    assert set(phone["gamma"]) == {"0", "0.4", "1"} and phone["gamma"]["0"] == {
        k: phone["methods"]["base"][k] for k in ("success_rate", "ci95", "episodes")}
    assert set(phone["robustness"]) == {"base", "pps", "task-proxy"}
    assert set(phone["paired"]) == {"base", "task-proxy"}  # PPS seed by seed against every other evaluation
    for other, pair in phone["paired"].items():
        assert pair["episodes"] == 2 and pair["both"] + pair["only_a"] == phone["methods"]["pps"]["successes"]
        assert pair["both"] + pair["only_b"] == phone["methods"][other]["successes"] and 0 < pair["p_value"] <= 1
    assert "Paired on the same 2 seeds (exact two-sided McNemar test): against " in report
    base_wins = phone["methods"]["base"]["successes"]
    assert set(phone["against_base"]) == {"pps", "task-proxy"}  # each method against the base: kept, turned
    for m, c in phone["against_base"].items():
        assert c["both"] + c["only_b"] == base_wins and c["both"] + c["only_a"] == phone["methods"][m]["successes"]
    pps = phone["against_base"]["pps"]
    assert f"| pps | {pps['both']} | {pps['only_a']} | {pps['p_value']:.3g} |" in report
    validated = phone["validated"]  # the validation protocol: chosen on seeds 3000.., measured on the main seeds
    assert (validated["validation_seed_start"], validated["validation_episodes"]) == (3000, 2)
    assert set(validated["methods"]) == {"base", "pps"} and set(validated["paired"]) == {"base"}
    chosen = json.loads((out / "stages" / "eval__phone__pps-validated.json").read_text())["result"]["validated"]
    order = ["pps-g0.4@1", "pps-g1@1", "pps-g0.4@2", "pps-g1@2"]  # --steps 2, budget 1 and 5 (clipped), gammas > 0
    assert [c for c, _ in chosen["candidates"]] == order
    wins = dict(chosen["candidates"])
    best = max(order, key=lambda c: (wins[c], -order.index(c)))
    row = validated["methods"]["pps"]
    assert f"pps-g{row['gamma']:g}@{row['steps']}" == best and len(row["episode_successes"]) == 2
    assert sum(row["episode_successes"]) == round(row["success_rate"] * 2)
    assert set(phone["alignment"]) == {"ref-base", "task-ref", "task-base", "tuned-base"}
    assert all(-1 <= v <= 1 for v in phone["alignment"].values())
    aligned = json.loads((out / "stages" / "alignment__phone.json").read_text())["result"]
    assert aligned["held_out_seeds"][0] == 200_000 and len(aligned["frames"]) == 4  # frames no method trained on
    assert {row: r["episodes"] for row, r in phone["upper_bound"].items()} == {"pps-privileged": 2,
                                                                            "pps-privileged-ref-base": 2}
    picks = phone["first_chunk"]["rows"]
    assert set(picks) == {"base", "task-proxy", "pps@0", "pps@0.4", "pps@1", "privileged",
                          "pps-privileged-ref-base@0.4", "pps-privileged@0.4"}
    assert picks["privileged"]["right_share"] == 1.0  # the oracle's first chunk is the expert's own
    assert picks["pps@0"]["picks"] == picks["base"]["picks"]  # gamma 0 is the base
    split = phone["first_chunk"]["outcomes"]  # each closed-loop episode under where its first chunk headed
    assert set(split) == set(picks) - {"privileged"}  # the oracle alone has no closed-loop evaluation
    for row, sides in split.items():
        assert sum(sum(c.values()) for c in sides.values()) == 2, row
        assert sum(sides["right"].values()) == round(2 * picks[row]["right_share"]), row
    assert split["pps@0.4"]["right"].get("success", 0) + split["pps@0.4"]["other"].get("success", 0) == \
        phone["methods"]["pps"]["successes"]
    assert "episodes ended, by where the first chunk headed" in report
    assert "## Upper bound and first-chunk picks" in report and "| phone | pps-privileged@0.4 | " in report
    for fig in ("success-phone", "gamma-phone", "robustness-phone", "steering-phone", "budget-phone",
                "budget-outcomes-phone", "limits-phone"):
        assert (out / "figures" / f"{fig}.png").stat().st_size > 1000, fig


def test_bench_log_tensorboard_gives_every_trained_stage_its_event_files(tiny_bench):
    out, _ = tiny_bench
    stages = {run.name: sorted(p.parent.name for p in run.glob("*/losses.jsonl"))
              for run in (out / "runs" / "phone").iterdir() if run.is_dir()}
    assert stages["pps"] == ["reference", "task"]
    for run, trained in stages.items():
        events = (out / "runs" / "phone" / run).glob("tensorboard/*/events.out.tfevents.*")
        assert sorted(p.parent.name for p in events) == trained, run


def test_bench_counts_failures_by_grasp_stage_on_the_evaluations_own_episodes(tiny_bench):
    from ppsmm.diagnostics.grasps import NO_DETAIL, failure_stages

    out, _ = tiny_bench
    summary = json.loads((out / "summary.json").read_text())
    grasps = summary["tasks"]["phone"]["grasps"]
    assert set(grasps) == {"base", "pps@1", "pps", "task-proxy@1", "task-proxy"}  # the base and the budget axis
    for row, g in grasps.items():
        evaluation = json.loads((out / "evals" / "phone" / f"{row}.json").read_text())
        assert g["evaluation"] == f"eval/phone/{row}" and g["successes"] == evaluation["successes"], row
        # these evaluations logged the grasp detail as they ran: counted from their episodes, not replayed
        assert g["replayed"] is False and g["identical"] is None, row
        assert g["failures"] == failure_stages(evaluation["per_episode"]), row
        assert g["successes"] + sum(g["failures"].values()) == 2 and NO_DETAIL not in g["failures"], row
        assert g["machine"] == "same machine", row
    report = (out / "REPORT.md").read_text().split("## How the grasps went")[1].split("## Robustness")[0]
    assert "Counted from the evaluation's own episodes (phone): base, pps@1, pps" in report
    assert "Replayed identically" not in report and "| task-proxy@1 | " in report
    assert (out / "figures" / "grasps-phone.png").stat().st_size > 1000


def test_an_evaluation_recorded_without_grasp_detail_is_replayed_and_compared(tiny_bench, tmp_path):
    # Evaluations from before the grasp tracker carry no detail: the study runs their episodes again.
    import shutil

    from ppsmm.bench.runner import Bench
    from ppsmm.bench.studies import grasps
    from ppsmm.cli import build_parser
    from ppsmm.commands.bench import build_config

    out, base = tiny_bench
    shutil.copytree(out / "data/phone", tmp_path / "data/phone")
    (tmp_path / "evals/phone").mkdir(parents=True)
    evaluation = json.loads((out / "evals/phone/base.json").read_text())
    old = dict(evaluation, per_episode=[{k: v for k, v in r.items() if k != "detail"}
                                        for r in evaluation["per_episode"]])
    (tmp_path / "evals/phone/base.json").write_text(json.dumps(old))
    bench = Bench(build_config(build_parser().parse_args(bench_args(tmp_path, base))), tmp_path, base)
    study = grasps(bench, "phone", "base")
    assert study["replayed"] is True and study["identical"] == study["episodes"] == 2
    counted = json.loads((out / "stages/grasps__phone__base.json").read_text())["result"]
    assert study["failures"] == counted["failures"] and study["per_episode"] == counted["per_episode"]


def test_bench_records_its_budget_and_evaluates_snapshots_along_the_budget_axis(tiny_bench):
    out, _ = tiny_bench
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["steps_per_stage"], summary["batch_size"], summary["budget_steps"]) == (2, 8, [1, 2])
    assert summary["stage_lr"] == {"task": 9e-4} and summary["lr"] == 3e-4
    assert summary["train_bf16"] is False and summary["inference_precision"] == "fp32"  # on any CPU by default
    assert "inference in fp32" in (out / "REPORT.md").read_text()
    phone = summary["tasks"]["phone"]
    stages = phone["stages"]["pps"]
    assert {s: (b["steps"], b["lr"]) for s, b in stages.items()} == {"reference": (2, 3e-4), "task": (2, 9e-4)}
    # FLOPs come from the cost stage's one-step trainings (counting is off in real runs: it is not bit-neutral).
    assert all(b["flops_per_step"] is None for b in stages.values())
    assert set(phone["flops_per_step"]) == {"pps"} and set(phone["flops_per_step"]["pps"]) == {"reference", "task"}
    assert all(n > 0 for n in phone["flops_per_step"]["pps"].values())
    assert not (out / "scratch" / "cost-phone-pps").exists()
    assert set(phone["budget"]) == {"pps", "task-proxy"}  # the budget methods whose run this bench trains
    for label, points in phone["budget"].items():
        assert set(points) == {"1", "2"}
        final = {k: phone["methods"][label][k] for k in ("success_rate", "ci95", "episodes", "outcomes")}
        assert points["2"] == final  # the last step is the main evaluation, not a second one
        assert sum(points["1"]["outcomes"].values()) == points["1"]["episodes"]  # every episode has an ending
        early = json.loads((out / "stages" / f"eval__phone__{label}@1.json").read_text())["result"]
        assert early["checkpoint"] == 1 and early["episodes"] == 2 and points["1"]["success_rate"] == early["success_rate"]
    report = (out / "REPORT.md").read_text()
    # 2 steps: fewer than train_clock.MIN_STEPS, so none can be called a stop
    assert all(b["paused_seconds"] == 0 for b in stages.values())
    assert "| phone | pps | reference | 2 | 0.0003 | 0 |" in report and "| phone | pps | task | 2 | 0.0009 | 0 |" in report
    assert " GFLOP" in report.split("## Cost")[1]
    assert "*final* reference" in report and "| task | method | step 1 | step 2 |" in report
    assert "![phone budget](figures/budget-phone.png)" in report
    ended = report.split("How phone's budget-axis episodes ended:")[1].split("![phone budget outcomes]")[0]
    for label in ("pps @ 1", "pps @ 2", "task-proxy @ 1", "task-proxy @ 2"):
        counts = phone["budget"][label.split(" @ ")[0]][label.split(" @ ")[1]]["outcomes"]
        assert f"| {label} | " in ended and sum(counts.values()) == 2, label


def test_status_lists_each_stage_as_done_running_or_pending_and_writes_nothing(tiny_bench, tmp_path, capsys):
    from filelock import FileLock

    out, base = tiny_bench
    before, report = stage_mtimes(out), (out / "REPORT.md").stat().st_mtime_ns
    capsys.readouterr()
    assert main(bench_args(out, base) + ["--status"]) == 0
    lines = capsys.readouterr().out.splitlines()
    from ppsmm.bench.stage_clock import stage_seconds

    spent = sum(stage_seconds(json.loads(p.read_text())) for p in (out / "stages").glob("*.json")) / 3600
    assert lines[-1] == f"{len(before)} of {len(before)} stages done ({spent:.1f} h of stage time), 0 running, 0 pending"
    assert any(line.split()[:2] == ["done", "train/phone/pps"] for line in lines)
    assert stage_mtimes(out) == before and (out / "REPORT.md").stat().st_mtime_ns == report
    # another worker rerunning a stage (e.g. after a changed setting) holds its lock: running, not done
    with FileLock(str(out / ".locks" / "eval__phone__pps.lock")):
        assert main(bench_args(out, base) + ["--status", "--only", "eval/phone/pps"]) == 0
    assert capsys.readouterr().out.splitlines() == ["  running  eval/phone/pps  (recorded before: running again)",
                                                    "             2 of 2 episodes logged",  # its log as it stands
                                                    "0 of 1 stages done (0.0 h of stage time), 1 running "
                                                    "(1 recorded before), 0 pending"]
    assert main(["bench", "--tasks", "phone", "--out", str(tmp_path), "--status"]) == 2
    assert "--status: expected a bench directory" in capsys.readouterr().err
    # a stage never recorded, held by a worker now: running, not "running again"
    from ppsmm.bench.ledger import Ledger
    from ppsmm.bench.status import StageState, stage_states

    ledger = Ledger(tmp_path)
    ledger.locks.mkdir(parents=True)
    with FileLock(str(ledger.locks / "train__phone__lora.lock")):
        held = stage_states(ledger, ["train/phone/lora", "eval/phone/lora"])
    assert held == [StageState("train/phone/lora", "running", None, None, False),
                    StageState("eval/phone/lora", "pending", None, None, False)]


def test_status_reads_how_far_a_running_training_has_got_from_its_checkpoints(tmp_path):
    from ppsmm.bench.status import episodes_logged, training_progress
    from ppsmm.checkpoint import write_json

    run = tmp_path / "runs" / "phone" / "pps"
    write_json(run / "reference" / "progress.json", {"step": 20000, "steps": 20000, "seconds": 6000.0})
    write_json(run / "task" / "progress.json", {"step": 5000, "seconds": 2000.0})  # before manifests had steps
    write_json(run / "run.json", {"train": {"steps": 20000}})
    assert training_progress(run) == ["reference: 20,000 of 20,000 steps, done",
                                      "task: 5,000 of 20,000 steps, 0.40 s/step so far, ~1.7 h to go"]
    write_json(run / "task" / "progress.json", {"step": 5000, "steps": 20000, "seconds": 2000.0,
                                                "recent": {"steps": 250, "seconds": 60.0}})
    assert training_progress(run)[1] == "task: 5,000 of 20,000 steps, 0.24 s/step lately, ~1.0 h to go"
    assert training_progress(tmp_path / "runs" / "phone" / "lora") == []  # not begun
    # Given the method's stages, one not begun is listed (the hours to go are then one stage's, not the run's), and
    # one copied from another run (a finished model, no checkpoint of its own) is done.
    shutil.rmtree(run / "task")
    assert training_progress(run, ("reference", "task")) == ["reference: 20,000 of 20,000 steps, done",
                                                             "task: not started, 20,000 steps"]
    write_json(run / "task" / "progress.json", {"step": 5000, "steps": 20000, "seconds": 2000.0,
                                                "recent": {"steps": 250, "seconds": 60.0}})
    (run / "reference" / "progress.json").unlink()
    write_json(run / "reference" / "model" / "config.json", {})  # adopted: `adopt_stage` copies the model alone
    assert training_progress(run, ("reference", "task")) == [
        "reference: done", "task: 5,000 of 20,000 steps, 0.24 s/step lately, ~1.0 h to go"]
    log = tmp_path / "evals" / "phone" / "pps.jsonl"
    log.parent.mkdir(parents=True)
    log.write_text('{"key": {}}\n{"seed": 1000}\n{"seed": 1001}\n{"seed": 1000}\n{"seed": 10')  # a kill's cut line
    assert episodes_logged(log, 100) == ["2 of 100 episodes logged"]
    assert episodes_logged(log.with_name("dsrl.jsonl"), 100) == []
    from types import SimpleNamespace

    from ppsmm.bench.status import bench_progress

    def run_dir(task, method):
        if method == "gone":
            raise KeyError(method)  # a plugin's method no longer registered
        return tmp_path / "runs" / task / method

    progress = bench_progress(SimpleNamespace(run_dir=run_dir, out=tmp_path, cfg=SimpleNamespace(episodes=100)))
    assert progress("train/phone/pps") == training_progress(run, ("reference", "task"))  # PPS's stages, in order
    assert progress("grasps/phone/pps@1000") == progress("train/phone/pps")  # a grasp replay rebuilds the run first
    assert progress("eval/phone/pps") == ["2 of 100 episodes logged"]
    assert progress("train/phone/gone") == [] and progress("latency/phone/pps") == []
    # Given the plan, a running stage with nothing of its own to show names what it waits on that is running.
    from filelock import FileLock

    from ppsmm.bench.ledger import Ledger

    ledger = Ledger(tmp_path)
    ledger.locks.mkdir(parents=True)
    bench = SimpleNamespace(run_dir=run_dir, out=tmp_path, cfg=SimpleNamespace(episodes=100), ledger=ledger)
    progress = bench_progress(bench, ["data/phone", "train/phone/pps", "latency/phone/pps"])
    assert progress("latency/phone/pps") == []  # nothing it needs is running
    with FileLock(str(ledger.locks / "train__phone__pps.lock")):
        assert progress("latency/phone/pps") == ["waits on train/phone/pps, running"]


def test_bench_rerun_reuses_stages_and_a_changed_setting_reruns_its_dependants(tiny_bench):
    out, base = tiny_bench
    before = stage_mtimes(out)
    assert main(bench_args(out, base)) == 0
    assert stage_mtimes(out) == before  # nothing reran, though the first run logged its curves and this one not
    # 3 episodes for the data, the trainings and two evaluations: the state halfway through a full rerun, where
    # some evaluations cover 3 seeds and the rest still 2 (a full rerun redoes every evaluation, ~3x slower)
    only = ["--only", "data/,train/,eval/phone/pps,eval/phone/base"]
    assert main(bench_args(out, base, episodes="3") + only) == 0
    after = stage_mtimes(out)
    assert after["train__phone__pps.json"] == before["train__phone__pps.json"]  # training reused
    assert after["data__phone.json"] == before["data__phone.json"]
    assert after["eval__phone__pps.json"] != before["eval__phone__pps.json"]  # evaluations redone with 3 episodes
    assert after["eval__phone__task-proxy.json"] == before["eval__phone__task-proxy.json"]  # not asked for
    result = json.loads((out / "evals" / "phone" / "pps.json").read_text())
    assert result["episodes"] == 3 and [r["seed"] for r in result["per_episode"]] == [1000, 1001, 1002]
    # the report pairs only evaluations on the same seeds: PPS with the base (3 each), not with the task proxy (2)
    paired = json.loads((out / "summary.json").read_text())["tasks"]["phone"]["paired"]
    assert "task-proxy" not in paired and paired["base"]["episodes"] == 3


def test_bench_rejects_bad_arguments(tiny_base, tmp_path, capsys):
    assert main(["bench", "--tasks", "phon", "--out", str(tmp_path)]) == 2
    assert "phone" in capsys.readouterr().err
    assert main(["bench", "--tasks", "phone", "--out", str(tmp_path), "--gammas", "0,-1"]) == 2
    assert "gamma" in capsys.readouterr().err
    assert main(["bench", "--tasks", "phone", "--out", str(tmp_path), "--latency-batches", "x"]) == 2
    assert "--latency-batches" in capsys.readouterr().err
    assert main(["bench", "--tasks", "phone", "--out", str(tmp_path), "--robustness", "base,task-prox"]) == 2
    assert "task-prox" in capsys.readouterr().err


def test_only_selects_exact_stages_or_whole_groups():
    from ppsmm.commands.bench import _stage_filter

    plan = ["train/phone/pps", "eval/marble/base", "latency/phone/pps", "latency/phone/pps-no-ref", "alignment/phone",
            "alignment/phone/tuned", "eval/phone/pps", "eval/phone-x/pps"]
    assert _stage_filter(("latency/phone/pps", "eval/"))(plan) == ["eval/marble/base", "latency/phone/pps",
                                                                   "eval/phone/pps", "eval/phone-x/pps"]
    # a planned stage's name selects it alone, not the stages named below it; a trailing '/' asks for the group
    assert _stage_filter(("alignment/phone",))(plan) == ["alignment/phone"]
    assert _stage_filter(("alignment/phone/",))(plan) == ["alignment/phone/tuned"]
    assert _stage_filter(("eval/phone",))(plan) == ["eval/phone/pps"]  # no stage of that name: the group
    assert _stage_filter(()) is None


def test_verdict_says_whether_pps_wins_and_whether_the_intervals_separate():
    from ppsmm.bench.report_tables import verdict

    def row(rate, lo, hi):
        return {"success_rate": rate, "ci95": [lo, hi]}

    losing = verdict("phone", {"base": row(0.2, 0.1, 0.3), "pps": row(0.33, 0.25, 0.43),
                               "lora-mm": row(0.53, 0.43, 0.62), "dsrl": row(0.27, 0.19, 0.36),
                               "specialist": row(0.42, 0.33, 0.52), "task-proxy": row(0.9, 0.8, 1.0)})
    assert losing[0] == ("**PPS does not win on phone**: 33% [25, 43], behind lora-mm 53% [43, 62], "
                         "specialist 42% [33, 52].")
    tied = verdict("marble", {"pps": row(0.0, 0.0, 0.04), "lora-mm": row(0.0, 0.0, 0.04)})
    assert tied[0] == "**PPS does not win on marble**: 0% [0, 4], tied with lora-mm."
    clear = verdict("phone", {"pps": row(0.8, 0.71, 0.87), "specialist": row(0.4, 0.31, 0.5)})
    assert clear[0].startswith("PPS leads every other method on phone; its interval is separated from")
    close = verdict("phone", {"pps": row(0.5, 0.4, 0.6), "specialist": row(0.45, 0.35, 0.55)})
    assert "overlaps the next best, specialist 45%" in close[0]
    assert verdict("phone", {"base": row(0.2, 0.1, 0.3), "pps": row(0.3, 0.2, 0.4)}) == []
    pairs = {"lora-mm": {"episodes": 100, "only_a": 10, "only_b": 25, "p_value": 0.0167},
             "base": {"episodes": 100, "only_a": 21, "only_b": 6, "p_value": 0.00592}}
    assert verdict("phone", {"base": row(0.2, 0.1, 0.3), "pps": row(0.33, 0.25, 0.43),
                             "lora-mm": row(0.53, 0.43, 0.62)}, pairs)[2] == (
        "Paired on the same 100 seeds (exact two-sided McNemar test): against lora-mm, PPS alone succeeds on 10 "
        "seeds and lora-mm alone on 25 (p = 0.0167); against base, PPS alone succeeds on 21 seeds and base alone "
        "on 6 (p = 0.00592).")


def test_limits_section_sets_steering_the_task_proxy_and_the_best_baseline_side_by_side():
    from ppsmm.methods.pps.report_limits import limits_section

    def row(rate, lo, hi):
        return {"success_rate": rate, "ci95": [lo, hi]}

    def entry(privileged, proxy_p):
        return {"methods": {"base": row(0.26, 0.18, 0.35), "pps": row(0.41, 0.32, 0.51),
                            "task-proxy": row(0.46, 0.37, 0.56), "pps-no-ref": row(0.9, 0.8, 1.0),
                            "residual": row(0.56, 0.46, 0.65), "specialist": row(0.36, 0.27, 0.46)},
                "gamma": {"0": row(0.26, 0.18, 0.35), "0.4": row(0.41, 0.32, 0.51), "1": row(0.43, 0.34, 0.53)},
                "upper_bound": {"pps-privileged": privileged} if privileged else {},
                "paired": {"task-proxy": {"only_a": 12, "only_b": 17, "p_value": proxy_p}},
                "budget": {"task-proxy": {"1000": row(0.56, 0.46, 0.65), "20000": row(0.46, 0.37, 0.56)}},
                "first_chunk": {"rows": {"base": {"right_share": 0.27}, "task-proxy": {"right_share": 0.63}}}}

    lines = limits_section(0.4, {"tasks": {"phone": entry(row(0.98, 0.93, 0.99), 0.46),
                                           "marble": entry(row(0.03, 0.01, 0.08), 0.01)}})
    text = "\n".join(lines)
    assert ("| phone | 26% [18, 35] (first chunk 27%) | 41% [32, 51] | 43% [34, 53] at gamma 1 | 98% [93, 99] "
            "| 46% [37, 56] (first chunk 63%) | residual 56% [46, 65] |") in lines  # an ablation is no baseline
    assert "Steering is not the limit on phone: steered by a privileged task proxy PPS succeeds in 98% [93, 99]" in text
    assert "Steering limits PPS on marble at gamma 0.4: even a privileged task proxy reaches only 3% [1, 8]" in text
    close = limits_section(0.4, {"tasks": {"phone": {**entry(row(0.98, 0.93, 0.99), 0.5),
                                                     "methods": {"pps": row(0.95, 0.89, 0.98)}}}})
    assert any("is within the interval of PPS steered by a privileged one, 98% [93, 99]" in line for line in close)
    assert "exact McNemar p = 0.46), a gap these seeds do not separate." in text  # p >= 0.05: no reading of it
    assert "p = 0.01): mixing in the base's field keeps part of the base's choice." in text
    assert "below residual, the best baseline (56% [46, 65]), with overlapping intervals." in text
    assert "the task proxy alone falls: 56% / 46% at 1,000 / 20,000 steps (first and last intervals overlap)." in text
    from ppsmm.methods.pps.report_limits import limit_rows

    bars = limit_rows(entry(row(0.98, 0.93, 0.99), 0.46), 0.4)
    assert [(b["method"], b["success_rate"]) for b in bars] == [
        ("base", 0.26), ("PPS\ngamma 0.4", 0.41), ("PPS\ngamma 1", 0.43),
        ("PPS gamma 0.4,\nprivileged\ntask proxy", 0.98), ("task proxy\nalone", 0.46),
        ("residual\n(best baseline)", 0.56)]
    assert "![phone limits](figures/limits-phone.png)" in limits_section(
        0.4, {"tasks": {"phone": entry(None, 0.5)}}, ("limits-phone",))
    pending = limits_section(0.4, {"tasks": {"phone": {**entry(None, 0.5), "methods": {"pps": row(0.4, 0.3, 0.5)},
                                                       "paired": {}, "budget": {}, "gamma": {}, "first_chunk": None}}})
    assert "| phone | pending | 40% [30, 50] | pending | pending | pending | pending |" in pending
    assert not any(line.startswith("- ") for line in pending)  # nothing measured, nothing concluded


def test_an_unfinished_run_is_resumed_when_its_key_matches_and_set_aside_never_deleted_when_not(tiny_bench, tmp_path):
    # A run the ledger has not recorded as finished (a killed stage) whose run.json predates a config field added
    # at its unkeyed default (here `train.count_flops`) is the same run: resumed, not retrained.
    import shutil

    from ppsmm.bench.runner import Bench
    from ppsmm.cli import build_parser
    from ppsmm.commands.bench import build_config

    out, base = tiny_bench
    for part in ("data/phone", "runs/phone/pps"):
        shutil.copytree(out / part, tmp_path / part)
    info = json.loads((tmp_path / "runs/phone/pps/run.json").read_text())
    del info["train"]["count_flops"]
    (tmp_path / "runs/phone/pps/run.json").write_text(json.dumps(info))
    weights = tmp_path / "runs/phone/pps/task/model/model.safetensors"
    before = weights.stat().st_mtime_ns
    bench = Bench(build_config(build_parser().parse_args(bench_args(tmp_path, base))), tmp_path, base)
    bench.train("phone", "pps")
    assert weights.stat().st_mtime_ns == before and not list((tmp_path / "runs/phone").glob("pps.superseded-*"))
    # Another budget: the finished run is moved aside with its weights, and the new one trained in its place.
    other = Bench(build_config(build_parser().parse_args(bench_args(tmp_path, base) + ["--steps", "3"])),
                  tmp_path, base)
    other.train("phone", "pps")
    kept = list((tmp_path / "runs/phone").glob("pps.superseded-*"))
    assert len(kept) == 1 and (kept[0] / "task/model/model.safetensors").stat().st_mtime_ns == before
    assert json.loads((tmp_path / "runs/phone/pps/run.json").read_text())["train"]["steps"] == 3


def test_an_evaluation_of_another_key_is_set_aside_not_deleted(tiny_bench, tmp_path):
    import shutil

    from ppsmm.bench.runner import Bench
    from ppsmm.cli import build_parser
    from ppsmm.commands.bench import build_config

    out, base = tiny_bench
    shutil.copytree(out / "data/phone", tmp_path / "data/phone")
    (tmp_path / "evals/phone").mkdir(parents=True)
    for name in ("base.json", "base.jsonl"):
        shutil.copy(out / "evals/phone" / name, tmp_path / "evals/phone" / name)
    (tmp_path / "stages").mkdir()
    record = json.loads((out / "stages/eval__phone__base.json").read_text())
    (tmp_path / "stages/eval__phone__base.json").write_text(json.dumps(dict(record, key="another-key")))
    old = (tmp_path / "evals/phone/base.jsonl").read_text()
    bench = Bench(build_config(build_parser().parse_args(bench_args(tmp_path, base))), tmp_path, base)
    assert bench.evaluate("phone", "base")["episodes"] == 2
    kept = sorted(p.name.split(".superseded-")[0] for p in (tmp_path / "evals/phone").glob("base.*.superseded-*"))
    assert kept == ["base.json", "base.jsonl"]
    assert next((tmp_path / "evals/phone").glob("base.jsonl.superseded-*")).read_text() == old
    assert json.loads((tmp_path / "stages/eval__phone__base.json").read_text())["key"] != "another-key"


def test_an_unfinished_evaluation_begun_on_another_machine_is_set_aside_and_run_again_here(tiny_bench, tmp_path):
    import shutil

    from ppsmm.bench.runner import Bench
    from ppsmm.cli import build_parser
    from ppsmm.commands.bench import build_config
    from ppsmm.machine import float_path, host

    out, base = tiny_bench
    shutil.copytree(out / "data/phone", tmp_path / "data/phone")
    (tmp_path / "evals/phone").mkdir(parents=True)
    header, *rows = (out / "evals/phone/base.jsonl").read_text().splitlines()
    first = json.loads(header)
    first["key"]["machine"] = {**first["key"]["machine"], "cpu": "Another CPU", "cpu_flags": "0" * 12}
    begun = "\n".join([json.dumps(first), rows[0]]) + "\n"  # one episode, then cut off: no stage record
    (tmp_path / "evals/phone/base.jsonl").write_text(begun)
    bench = Bench(build_config(build_parser().parse_args(bench_args(tmp_path, base))), tmp_path, base)
    result = bench.evaluate("phone", "base")
    assert result["episodes"] == 2 and result["machine"] == float_path("cpu")
    assert next((tmp_path / "evals/phone").glob("base.jsonl.superseded-*")).read_text() == begun
    assert json.loads((tmp_path / "stages/eval__phone__base.json").read_text())["machine"] == host()


def test_a_bench_whose_records_survived_but_not_its_data_or_runs_rebuilds_them_under_the_same_key(tiny_bench,
                                                                                                   tmp_path, capsys):
    # The records are committed, datasets and runs are not: on a new machine a recorded stage whose outputs are gone
    # is rebuilt (same seeds, same weights), and a dataset that comes out different stops the bench.
    import shutil

    from ppsmm.bench.runner import Bench
    from ppsmm.cli import build_parser
    from ppsmm.commands.bench import build_config

    out, base = tiny_bench
    for part in ("stages", "evals"):  # what results/bench commits
        shutil.copytree(out / part, tmp_path / part)
    recorded = json.loads((out / "stages/train__phone__pps.json").read_text())
    old = dict(recorded, result={k: v for k, v in recorded["result"].items() if k != "weights"})
    (tmp_path / "stages/train__phone__pps.json").write_text(json.dumps(old))  # a record from before the fingerprint
    data_record = json.loads((tmp_path / "stages/data__phone.json").read_text())
    tampered = dict(data_record, result=dict(data_record["result"], frames=data_record["result"]["frames"] + 1))
    (tmp_path / "stages/data__phone.json").write_text(json.dumps(tampered))
    bench = Bench(build_config(build_parser().parse_args(bench_args(tmp_path, base))), tmp_path, base)
    with pytest.raises(RuntimeError, match="data/phone: the dataset collected again differs from the recorded one"):
        bench.data("phone")
    (tmp_path / "stages/data__phone.json").write_text(json.dumps(data_record))
    shutil.rmtree(tmp_path / "data/phone")  # gone again: collected once more, now against the true record
    again = bench.data("phone")
    assert again["fingerprint"] == data_record["result"]["fingerprint"] and again["same_as_recorded"] is True
    assert "data/phone: collected again; its content is identical to the recorded one" in capsys.readouterr().out
    # The plan's own training stage takes the record as done; the run is rebuilt when a stage reads it.
    assert bench.train("phone", "pps", need_run=False) == old["result"]
    assert not bench.run_dir("phone", "pps").exists()
    rebuilt = bench.train("phone", "pps")
    printed = capsys.readouterr().out
    assert "train/phone/pps: recorded as done but its outputs are gone" in printed
    assert rebuilt["weights"] == recorded["result"]["weights"]  # tensor for tensor
    # The old record has no fingerprint: the rebuilt run replays the recorded evaluation's episodes instead.
    replayed = rebuilt["replayed"]
    recorded_eval = json.loads((tmp_path / "evals/phone/pps.json").read_text())
    n = recorded_eval["episodes"]  # every recorded episode (an earlier test may have added one)
    assert {k: replayed[k] for k in ("evaluation", "episodes", "identical")} == {
        "evaluation": "eval/phone/pps", "episodes": n, "identical": n}
    assert replayed["rebuilt"]["successes"] == recorded_eval["successes"]  # the same weights: the same result
    assert replayed["paired"]["only_a"] == replayed["paired"]["only_b"] == 0
    assert json.loads((tmp_path / "evals/phone/pps-rebuilt.json").read_text())["episodes"] == n  # kept beside it
    assert f"replays {n} of {n} recorded episodes of eval/phone/pps exactly" in printed
    evaluation = tmp_path / "evals/phone/pps.json"
    result = json.loads(evaluation.read_text())
    first = next(r for r in result["per_episode"] if r["seed"] == 1000)
    first["steps"] += 1  # the recorded weights ended it later ...
    first["success"] = not first["success"]  # ... and the other way
    evaluation.write_text(json.dumps(result))
    again = bench._replay("phone", "pps")
    assert again["identical"] == n - 1 and again["paired"]["only_a"] + again["paired"]["only_b"] == 1
    record = json.loads((tmp_path / "stages/train__phone__pps.json").read_text())
    assert record["rebuilt_from"] == old and record["key"] == recorded["key"]  # the earlier record, time and all
    assert bench.train("phone", "pps") == rebuilt  # present now: not rebuilt again
    from ppsmm.bench.report import write_report

    (tmp_path / "bench.json").write_text((out / "bench.json").read_text())
    # The earlier record has no fingerprint: whether the weights differ is not known.
    assert write_report(bench)["tasks"]["phone"]["rebuilt"] == {"pps": {**rebuilt["replayed"], "weights_differ": None}}
    assert (f"Rebuilt run `pps` (trained again under its recorded key): it replays {n} of {n} recorded episodes of "
            "`eval/phone/pps` exactly" in (tmp_path / "REPORT.md").read_text())
    from ppsmm.bench.report_tables import rebuilt_lines

    line = rebuilt_lines({"rebuilt": {"pps": again}})[0]  # weights that are not the recorded ones
    assert "came from other weights. Evaluated on the same seeds the rebuilt weights succeed in " in line
    assert f"exact McNemar p = {again['paired']['p_value']:.3g}" in line
    alike = rebuilt_lines({"rebuilt": {"pps": {**rebuilt["replayed"], "weights_differ": True}}})[0]
    assert "not the recorded run's (their fingerprints differ), yet they end every one" in alike  # not "same weights"
    succeeded = {**rebuilt["replayed"], "rebuilt": {**rebuilt["replayed"]["rebuilt"], "successes": 1}}
    assert "came from the same weights" in rebuilt_lines({"rebuilt": {"pps": succeeded}})[0]


def test_a_rebuilt_runs_weights_are_compared_with_those_that_made_the_recorded_evaluation():
    # The recorded evaluation ran with the first training's weights; a rebuild whose own replay ended some episode
    # differently did not make it, so a later rebuild is not compared with that one's fingerprint.
    from ppsmm.bench.lineage import weights_differ
    from ppsmm.bench.report_tables import rebuilt_lines

    def record(weights, replayed=None, earlier=None):
        result = {"weights": weights} if weights else {}
        return {"result": {**result, **({"replayed": replayed} if replayed else {})}, "rebuilt_from": earlier}

    otherwise, alike = {"identical": 3, "episodes": 10}, {"identical": 10, "episodes": 10}
    # `earlier`: the record the new rebuild (weights "c") replaces
    assert weights_differ(record("b", otherwise, record(None)), "c") is None  # the first training: unknown
    assert weights_differ(record("b", otherwise, record("a")), "c") is True
    assert weights_differ(record("b", otherwise, record("c")), "c") is False
    assert weights_differ(record("b", alike, record("a")), "c") is True  # b's replay was exact: b made them
    assert weights_differ(record("b", otherwise), "b") is None  # the same weights as b, whose replay differed
    assert weights_differ(None, "c") is None and weights_differ(record("c"), None) is None
    failures = {**alike, "evaluation": "eval/marble/pps", "rebuilt": {"successes": 0}}
    line = rebuilt_lines({"rebuilt": {"pps": failures}})[0]
    assert "all of them failures" in line and "same weights." in line and "came from the same weights" not in line
    # A rebuild with the fingerprint of the weights that made the evaluation is not replayed: it is listed as such.
    from ppsmm.bench.summary import _rebuilt_entry

    matched = _rebuilt_entry(record("06c02eebf47ab041", earlier=record("06c02eebf47ab041")))
    assert matched == {"weights_differ": False, "weights": "06c02eebf47ab041"}
    line = rebuilt_lines({"rebuilt": {"residual": matched}})[0]
    assert "Rebuilt run `residual`" in line and "tensor for tensor" in line and "`06c02eebf47a`" in line


def test_the_readmes_results_table_is_the_committed_summarys():
    """The README's benchmark table is `glance_table` of `results/bench/summary.json`, line for line: a synced
    summary with new numbers fails here until the README carries them."""
    from pathlib import Path

    from ppsmm.bench.report_glance import glance_table

    root = Path(__file__).resolve().parents[1]
    summary = json.loads((root / "results" / "bench" / "summary.json").read_text())
    table = glance_table(summary, summary["config"]["gamma"])
    readme = (root / "README.md").read_text().splitlines()
    assert table[0] in readme, "README: the benchmark table's header is missing"
    start = readme.index(table[0])
    assert readme[start:start + len(table)] == table


def test_the_readmes_stage_counts_are_the_committed_summarys():
    """The README's "N of the plan's M stages are recorded" and its pending count are those of
    `results/bench/summary.json` (recorded: the stages its machines table counts); once nothing is pending, the
    README's pending paragraph is gone."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    summary = json.loads((root / "results" / "bench" / "summary.json").read_text())
    recorded = sum(entry["stages"] for entry in summary["machines"].values())
    pending = len(summary["pending"])
    readme = (root / "README.md").read_text()
    said = re.search(r"(\d+) of the plan's (\d+) stages are recorded", readme)
    assert said, "README: the sentence 'N of the plan's M stages are recorded' is missing"
    assert (int(said[1]), int(said[2])) == (recorded, recorded + pending)
    if pending:
        assert f"**Pending ({pending} stages" in readme, f"README: the pending paragraph should count {pending}"
    else:
        assert "**Pending (" not in readme, "README: nothing is pending, but the pending paragraph is still there"


def test_the_report_is_redrawn_at_most_once_a_minute_unless_forced(monkeypatch):
    from ppsmm.bench import driver

    now, writes = [1000.0], []
    monkeypatch.setattr(driver.time, "monotonic", lambda: now[0])
    pace = driver.ReportPacer(lambda: writes.append(now[0]))
    pace()
    now[0] += driver.REPORT_EVERY_S - 1
    pace()
    assert writes == []  # stages that finish within a minute of the last drawing do not redraw it
    pace(force=True)  # a failed stage is shown at once
    now[0] += driver.REPORT_EVERY_S
    pace()
    assert writes == [1000.0 + driver.REPORT_EVERY_S - 1, 1000.0 + 2 * driver.REPORT_EVERY_S - 1]
