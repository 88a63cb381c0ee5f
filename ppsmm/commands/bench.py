"""`ppsmm bench --tasks marble,phone --out DIR`: the whole comparison, resumable stage by stage.

Datasets, trained runs and finished evaluations are reused while their configuration is unchanged; a killed run
continues. Writes DIR/REPORT.md, DIR/summary.json and DIR/figures/.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Callable, Sequence

from ppsmm import overrides
from ppsmm.bench import ALL_METHODS, BenchConfig, run_bench
from ppsmm.bench.config import BUDGET_METHODS, BUDGET_STEPS, GAMMAS, ROBUSTNESS_METHODS, run_owner
from ppsmm.bench.extra_policies import check_folders, parse_extra_policies
from ppsmm.bench.sharing import TaskLocks
from ppsmm.commands.errors import CommandError
from ppsmm.commands.options import (add_base_argument, add_config_arguments, add_device_argument, add_log_argument,
                                    add_precision_argument, check_schedule)
from ppsmm.curves import check_log
from ppsmm.precision import resolve_device, resolve_precision
from ppsmm.registry import METHODS, TASKS
from ppsmm.specs import SpecError
from ppsmm.steering import DEFAULT_STEERING_STRENGTH, check_strength


EXECUTORS = ("inprocess", "ray")


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _batches(text: str) -> tuple[int, ...]:
    try:
        batches = tuple(int(b) for b in _names(text))
    except ValueError as err:
        raise CommandError(f"--latency-batches: expected comma-separated integers, got {text!r}") from err
    if not batches or min(batches) < 1:
        raise CommandError(f"--latency-batches: expected integers >= 1, got {text!r}")
    return batches


def _steps(text: str) -> tuple[int, ...]:
    try:
        steps = tuple(int(s) for s in _names(text))
    except ValueError as err:
        raise CommandError(f"--budget-steps: expected comma-separated integers, got {text!r}") from err
    if any(s < 1 for s in steps):
        raise CommandError(f"--budget-steps: expected integers >= 1, got {text!r}")
    return steps


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--tasks", default="marble,phone", help="comma-separated tasks")
    parser.add_argument("--out", type=Path, required=True, help="benchmark directory (resumed if it exists)")
    parser.add_argument("--methods", default=",".join(ALL_METHODS), help="comma-separated methods of the main table")
    parser.add_argument("--robustness", default=None,
                        help=f"methods evaluated under perturbation ('' for none; default: those of "
                             f"{','.join(ROBUSTNESS_METHODS)} whose method is in --methods)")
    add_base_argument(parser)
    parser.add_argument("--demos", type=int, default=50, help="scripted demos per task (seeds 0..N-1)")
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes per method and task")
    parser.add_argument("--seed-start", type=int, default=1000, help="episode i uses seed S+i (every method)")
    parser.add_argument("--steps", type=int, default=BenchConfig.train.steps,
                        help="gradient steps of every trained stage (DSRL caps its own)")
    parser.add_argument("--budget-steps", default=",".join(map(str, BUDGET_STEPS)),
                        help="steps of each stage at which the budget-axis methods are evaluated again, clipped to "
                        "--steps ('' for none)")
    parser.add_argument("--validation-episodes", type=int, default=BenchConfig.validation_episodes,
                        help="validation layouts of the validation protocol: every trained method's snapshots and "
                        "gammas evaluated there, the best evaluated on the evaluation seeds (0: off; default "
                        "%(default)s)")
    parser.add_argument("--validation-seed-start", type=int, default=BenchConfig.validation_seed_start,
                        help="first validation seed (default %(default)s; apart from the demos, the evaluation seeds "
                        "and the held-out episodes)")
    parser.add_argument("--budget-methods", default=",".join(BUDGET_METHODS),
                        help="methods (or diagnostics) of the budget axis; those the bench trains anyway are evaluated")
    parser.add_argument("--gamma", type=float, default=DEFAULT_STEERING_STRENGTH,
                        help="steering strength of the main PPS rows (the sweep covers the others)")
    parser.add_argument("--gammas", default=",".join(f"{g:g}" for g in GAMMAS), help="PPS sweep")
    parser.add_argument("--steering-schedule", default="constant", metavar="SPEC",
                        help="gamma over denoising time for every steering row (`ppsmm eval --help`)")
    parser.add_argument("--num-envs", type=int, default=4, help="environments stepped in lockstep per evaluation")
    parser.add_argument("--alignment-frames", type=int, default=32,
                        help="frames of the velocity-alignment measurement, drawn from the held-out episodes")
    parser.add_argument("--held-out-demos", type=int, default=BenchConfig.held_out_demos,
                        help="expert episodes (seeds 200000..) collected for the alignment study only")
    parser.add_argument("--latency-chunks", type=int, default=10, help="timed chunks per latency measurement")
    parser.add_argument("--latency-batches", default="1,100", help="batch sizes of the chunk-latency measurement")
    parser.add_argument("--extra-policies", default="", metavar="NAME=lerobot:PATH,...",
                        help="lerobot policy checkpoints (a pretrained_model folder lerobot-train saved: ACT, "
                        "Diffusion, SmolVLA, ...) evaluated as rows NAME of the comparison on the evaluation seeds: "
                        "NAME=lerobot:PATH on every task, TASK:NAME=lerobot:PATH on TASK alone (docs/benchmark.md)")
    parser.add_argument("--only", default="", help="comma-separated stage names or groups to run, e.g. 'eval/' (every "
                        "evaluation), 'train/phone' (Phone's training), 'latency/phone/pps' (that stage only: a stage's own name "
                        "never selects the stages below it; end it with '/' for those)")
    parser.add_argument("--status", action="store_true",
                        help="print each planned stage (of --only's selection), in the order a run takes them, as done, "
                        "running or pending, and exit "
                        "without running or writing anything")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="config override: proxy.<key>, train.<key>, augment.<key>, eval.<task option> "
                             "(e.g. eval.max_steps=10, augment.cached_views=8)")
    parser.add_argument("--executor", choices=EXECUTORS, default="inprocess",
                        help="inprocess: stages one after another in this process; ray: each stage a Ray task "
                        "(pip install 'ppsmm[ray]'), in parallel where their dependencies allow")
    parser.add_argument("--address", default=None,
                        help="with --executor ray: the cluster to join (e.g. HEAD:6379 or auto; default: start a "
                        "local Ray instance)")
    parser.add_argument("--retries", type=int, default=2,
                        help="with --executor ray: runs again of a failed or killed stage before it is reported")
    parser.add_argument("--stage-cpus", type=int, default=1,
                        help="with --executor ray: CPUs (and torch threads) of each stage task")
    add_device_argument(parser)
    add_precision_argument(parser)
    add_log_argument(parser, "OUT/runs/<task>/<method>")
    add_config_arguments(parser, "bench")


def default_robustness(methods: tuple[str, ...]) -> tuple[str, ...]:
    """The default robustness rows whose run a method of the main table trains or is (the base's always): a bench
    of `base,<a plugin method>` evaluates no other method under perturbation."""
    wanted = {run_owner(m) for m in methods}  # a row is a method of the table, or a diagnostic of one's run
    return tuple(m for m in ROBUSTNESS_METHODS if m in methods or (m not in METHODS and run_owner(m) in wanted))


def build_config(args: argparse.Namespace) -> BenchConfig:
    tasks, methods = _names(args.tasks), _names(args.methods)
    robust = _names(args.robustness) if args.robustness is not None else default_robustness(methods)
    budget_methods = _names(args.budget_methods)
    if not tasks:
        raise CommandError("--tasks: expected at least one task, got none")
    for t in tasks:
        TASKS.get(t)
    for m in set(methods) | set(robust) | set(budget_methods):
        run_owner(m)  # a registered method or a method's diagnostic; an unknown name raises with close matches
    for what, value in (("--demos", args.demos), ("--episodes", args.episodes), ("--steps", args.steps),
                        ("--num-envs", args.num_envs), ("--held-out-demos", args.held_out_demos),
                        ("--alignment-frames", args.alignment_frames)):
        if value < 1:
            raise CommandError(f"{what} must be >= 1, got {value}")
    try:
        gammas = tuple(check_strength(float(g)) for g in _names(args.gammas))
    except ValueError as err:
        raise CommandError(f"--gammas: {err}") from err
    extra = _extra_policies(args.extra_policies, tasks)
    try:
        cfg = BenchConfig(tasks=tasks, methods=methods, robustness=robust, demos=args.demos, episodes=args.episodes,
                          seed_start=args.seed_start, gamma=check_strength(args.gamma), gammas=gammas,
                          num_envs=args.num_envs, alignment_frames=args.alignment_frames,
                          held_out_demos=args.held_out_demos,
                          latency_chunks=args.latency_chunks, latency_batches=_batches(args.latency_batches),
                          budget_steps=_steps(args.budget_steps), budget_methods=budget_methods,
                          validation_episodes=args.validation_episodes,
                          validation_seed_start=args.validation_seed_start, extra_policies=extra)
    except SpecError as err:
        raise CommandError(f"--validation-episodes / --validation-seed-start: {err}") from None
    sets = overrides.parse_sets(args.sets)
    task_sets = {k.split(".", 1)[1]: v for k, v in sets.items() if k.startswith("eval.")}
    other = {k: v for k, v in sets.items() if not k.startswith("eval.")}
    bf16 = resolve_precision(args.precision, resolve_device(args.device))  # `--set train.bf16` may override it
    train = cfg.train.__class__(**{**cfg.train.__dict__, "steps": args.steps, "bf16": bf16})
    # Each trained method's own config is the section named after it (`--set pps.distill.rollouts=4`).
    own = {m: METHODS.get(m).Config() for m in cfg.methods_to_train()}
    sections = overrides.apply_all({"proxy": cfg.proxy, "train": train, "augment": cfg.augment, **own}, other)
    changed = {m: sections[m] for m in own if sections[m] != own[m]}
    cfg = cfg.__class__(**{**cfg.__dict__, "proxy": sections["proxy"], "train": sections["train"],
                           "augment": sections["augment"], "task_overrides": task_sets,
                           "precision": args.precision, "method_configs": changed,
                           "allow_sighted_base": args.allow_sighted_base,
                           "steering_schedule": check_schedule(args.steering_schedule)})
    cfg.proxy.check()  # the proxy's widths agree: refused here, not when the first stage builds it
    cfg.budget_labels()  # every budget-axis method must load snapshots: refused here, not after training
    return cfg


def _extra_policies(value: str | list[str], tasks: tuple[str, ...]) -> dict[str, dict[str, str]]:
    """`--extra-policies` (or a config file's `extra_policies`, a string or a list) per task, each checkpoint's
    folder checked here rather than when its stage runs, after hours of training."""
    try:
        extra = parse_extra_policies(value, tasks)
        check_folders(extra)
    except (SpecError, FileNotFoundError) as err:
        raise CommandError(f"--extra-policies: {err}") from None
    return extra


def _stage_filter(items: tuple[str, ...]) -> Callable[[Sequence[str]], list[str]] | None:
    """`--only`: the plan's stage names selected by `items`. An item that is the name of a planned stage selects that
    stage alone (`alignment/phone` is not also the group of `alignment/phone/tuned`, whose LoRA training costs
    hours; `latency/phone/pps` does not select `latency/phone/pps-no-ref`); any other item, or one ending in `/`,
    selects the group it names (`eval/phone` holds `eval/phone/pps` but not `eval/phone-x/...`)."""
    if not items:
        return None

    def select(names: Sequence[str]) -> list[str]:
        planned = set(names)
        groups = tuple(item.rstrip("/") + "/" for item in items if item.endswith("/") or item not in planned)
        return [n for n in names if n in items or n.startswith(groups)]

    return select


def _command_without_only(argv: list[str]) -> str:
    """The reproducing command: `--only` selects stages of the same benchmark, so it is not part of it."""
    kept, skip = [], False
    for item in argv:
        if skip:
            skip = False
        elif item == "--only":
            skip = True
        elif not item.startswith("--only="):
            kept.append(item)
    return shlex.join(["ppsmm", *kept])


def _print_status(cfg: BenchConfig, args: argparse.Namespace) -> int:
    from ppsmm.bench.plan import bench_plan
    from ppsmm.bench.runner import Bench
    from ppsmm.bench.stage_graph import dependencies, run_grouped
    from ppsmm.bench.status import bench_progress, format_status, stage_states

    if not (args.out / "stages").is_dir():
        raise CommandError(f"--status: expected a bench directory with stage records in {args.out / 'stages'}, "
                           "got none (nothing has run there)")
    bench = Bench(cfg, args.out, args.base, _command_without_only(sys.argv[1:]))
    names = [n for n, _ in bench_plan(bench)]
    only = _stage_filter(_names(args.only))
    shown = run_grouped(names if only is None else only(names), dependencies(names))  # the order a run takes
    print(format_status(stage_states(bench.ledger, shown, bench_progress(bench, names))))
    return 0


def build_executor(args: argparse.Namespace):
    """None for the in-process executor; the Ray executor (ray imported only when it runs) otherwise."""
    device = resolve_device(args.device)
    if args.retries < 0:
        raise CommandError(f"--retries: expected an integer >= 0, got {args.retries}")
    if args.stage_cpus < 1:
        raise CommandError(f"--stage-cpus: expected an integer >= 1, got {args.stage_cpus}")
    if args.executor == "inprocess":
        if args.address is not None:
            raise CommandError(f"--address: expected with --executor ray, got --executor {args.executor}")
        return None
    from ppsmm.bench.ray_executor import RayExecutor

    return RayExecutor(address=args.address, retries=args.retries, plugins=tuple(args.plugin),
                       cpus_per_stage=args.stage_cpus,
                       gpus_per_stage=1 if device.type == "cuda" else 0, device=device.type)


def run_note(cfg: BenchConfig, base: Path | None) -> dict:
    """What a whole run says of itself beside its task locks (`TaskLocks`): every setting but the task list, and
    `--base`; a second whole run with the same note joins it."""
    return {"bench_config": {k: v for k, v in cfg.to_dict().items() if k != "tasks"},
            "base": None if base is None else str(base)}


def run(args: argparse.Namespace) -> int:
    cfg = build_config(args)
    check_log(args.log)  # a missing tensorboard package fails here, not after the first stage
    if args.status:
        return _print_status(cfg, args)
    executor = build_executor(args)
    only = _stage_filter(_names(args.only))
    device = resolve_device(args.device)  # in-process stages run there; Ray workers get it through the executor
    # A whole run holds its tasks of a bench folder; a second whole run of the same configuration joins it (the two
    # split the stages), one of another configuration is refused (`ppsmm.bench.sharing`). An `--only` run takes its
    # stages' own locks alone (`ppsmm.bench.ledger`), so `--only train/` and `--only eval/` of one task share the
    # folder too (docs/benchmark.md).
    with TaskLocks(args.out, cfg.tasks if only is None else (), run_note(cfg, args.base)) as locks:
        summary = run_bench(cfg, args.out, args.base, _command_without_only(sys.argv[1:]), only, executor,
                            device if executor is None else None, args.log, joined=bool(locks.joined),
                            between_stages=locks.take_over)
    for task, entry in summary["tasks"].items():
        for method, r in entry["methods"].items():
            lo, hi = r["ci95"]
            print(f"{task:<8} {method:<12} {100 * r['success_rate']:>5.0f}%  [{100 * lo:.0f}, {100 * hi:.0f}]")
    print(f"report: {args.out / 'REPORT.md'}  ({len(summary['pending'])} stages pending, "
          f"{len(summary['errors'])} failed)")
    return 1 if summary["errors"] else 0
