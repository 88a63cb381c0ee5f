"""`summary.json`: the bench's machine-readable result, read off the ledger's stage records (success and
intervals per method and external policy, the gamma sweep, robustness, alignment, same-seed pairings, the budget
axis, the upper bound and first-chunk picks, grasp studies, rebuilt runs, stage budgets and machines).
`ppsmm.bench.report` renders it."""
from __future__ import annotations

from typing import Any, Mapping

from ppsmm.bench.config import ALL_METHODS, budget_label, diagnostic_owner, run_owner
from ppsmm.bench.extra_policies import extra_episodes, extra_rows
from ppsmm.bench.lineage import weights_differ
from ppsmm.bench.machines import replay_machine_note, stage_machines, train_machines
from ppsmm.bench.plan import bench_plan
from ppsmm.bench.validation import SUFFIX as VALIDATED, validated_block, validated_methods
from ppsmm.checkpoint import read_json
from ppsmm.evaluation import paired_comparison


def _labels(cfg) -> list[str]:
    """Every row label the report may show: the default comparison, the configured methods, the diagnostics."""
    return list(dict.fromkeys([*ALL_METHODS, *cfg.methods, *cfg.robustness]))


def owner_of(label: str) -> str:
    """The method whose run a row label uses; a label no longer registered (a plugin not loaded) is its own."""
    try:
        return run_owner(label)
    except KeyError:
        return label


def is_diagnostic(label: str) -> bool:
    try:
        return diagnostic_owner(label) is not None
    except KeyError:
        return False


def _episode_rows(bench, task: str, labels: list[str]) -> dict[str, list[dict]]:
    """Each evaluated label's `per_episode` rows, read once per task for every pairing."""
    evals = bench.out / "evals" / task
    return {m: read_json(evals / f"{m}.json")["per_episode"] for m in labels if (evals / f"{m}.json").is_file()}


def _paired(rows: dict[str, list[dict]], against: str, reverse: bool = False) -> dict[str, dict]:
    """`against` and every other label in `rows`, seed by seed: `paired_comparison(against, label)`, or
    `(label, against)` when `reverse`. A label whose evaluation covers other seeds (a rerun with another episode
    count, half redone) is left out until both cover the same."""
    if against not in rows:
        return {}
    out = {}
    for m, r in rows.items():
        if m == against:
            continue
        try:
            out[m] = paired_comparison(r, rows[against]) if reverse else paired_comparison(rows[against], r)
        except ValueError:  # different seeds: not yet comparable
            continue
    return out


def stage_commits(records: Mapping[str, Mapping[str, Any]]) -> dict[str, int]:
    """`{commit: stages recorded at it}` over the stages whose result names its commit (trainings, evaluations,
    studies of them), most first: a bench resumed across sessions, or shared by processes started from different
    checkouts, may mix commits whose stage keys agree (`bench.json`'s `commit` is only where its record began)."""
    counts: dict[str, int] = {}
    for record in records.values():
        result = record.get("result")
        commit = result.get("commit") if isinstance(result, Mapping) else None
        if isinstance(commit, str):
            counts[commit] = counts.get(commit, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def summarize(bench) -> dict[str, Any]:
    records, cfg = bench.ledger.records(), bench.cfg
    results = {name: record["result"] for name, record in records.items()}
    plan = [n for n, _ in bench_plan(bench)]
    summary: dict[str, Any] = {"config": cfg.to_dict(), "base_sha256": bench.base_sha, "tasks": {},
                               "pending": [n for n in plan if n not in results],
                               "errors": dict(bench.errors)}
    summary.update({k: v for k, v in read_json(bench.out / "bench.json").items() if k in ("commit", "command")})
    summary.update(steps_per_stage=cfg.train.steps, batch_size=cfg.train.batch_size, lr=cfg.train.lr,
                   stage_lr=dict(cfg.train.stage_lr), budget_steps=list(cfg.budget_points()),
                   train_bf16=cfg.train.bf16, inference_precision=bench.precision)
    for task in cfg.tasks:
        entry: dict[str, Any] = {"methods": {}, "gamma": {}, "robustness": {}, "alignment": None,
                                 "data": results.get(f"data/{task}")}
        for m in _labels(cfg):
            ev = results.get(f"eval/{task}/{m}")
            if ev is None:
                continue
            row = {k: ev[k] for k in ("success_rate", "ci95", "episodes", "successes")}
            row["outcomes"] = ev.get("outcomes")
            train = results.get(f"train/{task}/{owner_of(m)}")
            row["train_seconds"] = train["train_seconds"] if train else (0.0 if m == "base" else None)
            row["trainable_parameters"] = sum(train["parameters"].values()) if train else 0
            lat = results.get(f"latency/{task}/{m}")
            if m == "base":  # the base is timed beside every method; its row shows it beside the primary (or any)
                lat = results.get(f"latency/{task}/{cfg.primary_method()}") or next(
                    (v for k, v in results.items() if k.startswith(f"latency/{task}/")), None)
            row["chunk_latency_ms"] = ({b: v["p50_ms"] for b, v in lat[m].items()} if lat and m in lat else None)
            row["base_chunk_latency_ms_same_run"] = ({b: v["p50_ms"] for b, v in lat["base"].items()} if lat else None)
            entry["methods"][m] = row
        primary = cfg.primary_method()  # its gamma sweep, where it steers: `<primary>-g<g>` beside its main row
        sweep = {cfg.gamma: results.get(f"eval/{task}/{primary}"), 0.0: results.get(f"eval/{task}/base")}
        sweep.update({g: results.get(f"eval/{task}/{primary}-g{g:g}") for g in cfg.gammas if g not in sweep})
        entry["gamma"] = {f"{g:g}": {"success_rate": r["success_rate"], "ci95": r["ci95"], "episodes": r["episodes"]}
                          for g, r in sorted(sweep.items()) if r is not None and g in cfg.gammas}
        for m in cfg.robustness:
            hit, calm = results.get(f"eval/{task}/{m}-perturbed"), results.get(f"eval/{task}/{m}")
            if hit and calm:
                entry["robustness"][m] = {"undisturbed": calm["success_rate"], "perturbed": hit["success_rate"],
                                          "perturbed_ci95": hit["ci95"], "drop": calm["success_rate"] - hit["success_rate"],
                                          "perturb_at": hit["perturb_at"]}
        cosine = {**(results.get(f"alignment/{task}") or {}).get("cosine", {}),
                  **{k: v for k, v in (results.get(f"alignment/{task}/tuned") or {}).get("cosine", {}).items()
                     if k.startswith("tuned")}}
        if cosine:
            entry["alignment"] = {pair: v["mean"] for pair, v in cosine.items()}
            entry["alignment_per_step"] = {pair: v["per_step"] for pair, v in cosine.items()}
        extras = extra_rows(cfg, results, task)  # external policies (`ppsmm.bench.extra_policies`), by NAME
        entry["methods"].update(extras)
        rows = {**_episode_rows(bench, task, [m for m in entry["methods"] if m not in extras]),
                **extra_episodes(bench, task, list(extras))}
        entry["paired"] = _paired(rows, cfg.primary_method())
        entry["against_base"] = _paired(rows, "base", reverse=True)
        entry["validated"] = _validated(bench, results, task, rows)
        entry["budget"] = _budget(bench, results, task)
        entry["flops_per_step"] = results.get(f"cost/{task}")  # {method: {stage: FLOPs of one training step}}
        entry["upper_bound"] = {name.split("/", 2)[2]: {k: r[k] for k in ("success_rate", "ci95", "episodes")}
                                for name in plan if name.startswith(f"upper-bound/{task}/")
                                and (r := results.get(name))}  # a method's upper-bound rows, in plan order
        picks = results.get(f"first-chunk/{task}")
        entry["first_chunk"] = None if picks is None else {
            "candidates": picks["candidates"],
            "rows": {n: {k: v for k, v in r.items() if k != "per_seed"} for n, r in picks["rows"].items()},
            "outcomes": _first_chunk_outcomes(bench, task, picks, rows)}
        entry["grasps"] = {k.split("/", 2)[2]: _grasp_entry(results, k)
                           for k in plan if k.startswith(f"grasps/{task}/") and k in results}  # plan order
        entry["rebuilt"] = {k.rsplit("/", 1)[1]: _rebuilt_entry(records[k]) for k in results
                            if k.startswith(f"train/{task}/") and records[k].get("rebuilt_from")}
        entry["stages"] = {m: r["stages"] for k, r in results.items() if k.startswith(f"train/{task}/")
                           and "stages" in r for m in [k.rsplit("/", 1)[1]]}
        entry["train_machines"] = {m: train_machines(entry["stages"].get(m), records.get(f"train/{task}/{m}"))
                                   for m in entry["stages"]}
        summary["tasks"][task] = entry
    summary["machines"] = stage_machines(records)
    summary["stage_commits"] = stage_commits(records)
    return summary


def _validated(bench, results: dict, task: str, rows: dict[str, list[dict]]) -> dict | None:
    """The validation protocol's block (`ppsmm.bench.validation.validated_block`) with the primary method's
    validated choice paired seed by seed against every other validated row (`paired`: two-sided exact McNemar
    `p_value` and the one-sided `p_a_better`, the primary better)."""
    labels = [f"{m}{VALIDATED}" for m in validated_methods(bench.cfg)]
    rows = {**rows, **_episode_rows(bench, task, labels)}
    block = validated_block(bench, results, task, rows)
    if block is None:
        return None
    primary = bench.cfg.primary_method()
    mine = rows.get(f"{primary}{VALIDATED}")
    block["paired"] = {} if mine is None else {
        m: pair for m, r in block["methods"].items() if m != primary  # base and external rows: their own evaluation
        for pair in [_pair_or_none(mine, rows.get(m if m == "base" or r.get("external") else f"{m}{VALIDATED}"))]
        if pair}
    return block


def _pair_or_none(a: list[dict], b: list[dict] | None) -> dict | None:
    try:
        return None if b is None else paired_comparison(a, b)
    except ValueError:  # different seeds: not yet comparable
        return None


def _rebuilt_entry(record: dict) -> dict:
    """A rebuilt run's replay of the recorded evaluation, and whether its weights are not those that made it. A
    rebuild whose fingerprint is that of the weights that made the evaluation is not replayed (`runner.Bench.train`):
    its entry is the fingerprint alone."""
    result = record["result"]
    differ = weights_differ(record.get("rebuilt_from"), result.get("weights"))
    if "replayed" not in result:
        return {"weights_differ": differ, "weights": result.get("weights")}
    return {**result["replayed"], "weights_differ": differ}


def _grasp_entry(results: dict, name: str) -> dict:
    """A grasp stage's counts, and whether its replay ran on its evaluation's machine (`machine`)."""
    grasp = results[name]
    entry = {f: grasp.get(f) for f in ("episodes", "successes", "failures", "identical", "evaluation")}
    entry["replayed"] = grasp.get("replayed", True)  # studies from before the field all replayed
    recorded = results.get(grasp.get("evaluation") or "") or {}
    entry["machine"] = replay_machine_note(recorded.get("machine"), grasp.get("machine"))
    return entry


def _evaluation_of(row: str, gamma: float, primary: str) -> str:
    """The evaluation label behind a first-chunk row: `<primary>@<g>` is the primary's own at the bench's gamma,
    `base` at 0 and `<primary>-g<g>` otherwise; another row at the bench's gamma (a privileged one) is its
    upper-bound evaluation; others are their own."""
    name, _, at = row.partition("@")
    if not at:
        return row
    g = float(at)
    if name == primary:
        return primary if g == gamma else "base" if g == 0 else f"{primary}-g{g:g}"
    return name if g == gamma else row


def _first_chunk_outcomes(bench, task: str, picks: dict,
                          episodes: dict[str, list[dict]]) -> dict[str, dict[str, dict[str, int]]]:
    """`{row: {"right" | "other": {outcome: episodes}}}`: how each closed-loop episode ended, split by whether the
    policy's first chunk on that seed headed for the right object, e.g. whether a failure to lift follows a turn
    away from a wrong first choice or a miss of the right one. `episodes`: the per-episode rows already read
    (`_episode_rows`); the other evaluations are read here. Rows without a per-episode evaluation are left out."""
    right = [picks["candidates"][i] for i in picks["right"]]
    primary = bench.cfg.primary_method()
    wanted = {row: _evaluation_of(row, bench.cfg.gamma, primary) for row, r in picks["rows"].items() if "per_seed" in r}
    episodes = {**_episode_rows(bench, task, [e for e in set(wanted.values()) if e not in episodes]), **episodes}
    out: dict[str, dict[str, dict[str, int]]] = {}
    for row, r in picks["rows"].items():
        if row not in wanted or wanted[row] not in episodes:
            continue
        ended = {e["seed"]: e.get("outcome") or ("success" if e["success"] else "failure")
                 for e in episodes[wanted[row]]}
        split: dict[str, dict[str, int]] = {"right": {}, "other": {}}
        for i, pick in enumerate(r["per_seed"]):
            outcome = ended.get(bench.cfg.seed_start + i)
            if outcome is not None:
                side = split["right" if pick == right[i] else "other"]
                side[outcome] = side.get(outcome, 0) + 1
        out[row] = split
    return out


def _budget(bench, results: dict, task: str) -> dict[str, dict[str, dict]]:
    """`{label: {step: {success_rate, ci95, episodes, outcomes}}}` of the budget axis (the last step is the final
    model)."""
    out: dict[str, dict[str, dict]] = {}
    for m in bench.cfg.budget_labels():
        for step in bench.cfg.budget_points():
            final = step >= bench.cfg.train.steps
            ev = results.get(f"eval/{task}/{m}" if final else f"eval/{task}/{budget_label(m, step)}")
            if ev is not None:
                point = {k: ev[k] for k in ("success_rate", "ci95", "episodes")}
                out.setdefault(m, {})[str(step)] = {**point, "outcomes": ev.get("outcomes")}
    return out
