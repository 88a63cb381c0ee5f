"""`ppsmm eval --task T (--run RUN | --method base | --policy lerobot:PATH) --episodes N --seed-start S
--out FILE.json [--gamma G] [--checkpoint STEP] [--diagnostic NAME]`."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from ppsmm.output_lock import output_lock
from ppsmm.bases import make_base
from ppsmm.bases.factory import scheme_of
from ppsmm.commands.errors import CommandError
from ppsmm.commands.options import add_base_argument, check_schedule, add_config_arguments, add_device_argument, add_precision_argument
from ppsmm.envs import make_task
from ppsmm.evaluation import check_request, evaluate
from ppsmm.lerobot_policy import is_lerobot_spec, load_for_task
from ppsmm.methods import load_run
from ppsmm.methods.common import run_label
from ppsmm.overrides import parse_sets
from ppsmm.plots.video import EpisodeVideos, VideoTitle
from ppsmm.policies import BaseAlone, base_device
from ppsmm.precision import resolve_device
from ppsmm.provenance import base_fingerprint
from ppsmm.registry import METHODS, TASKS
from ppsmm.steering import DEFAULT_STEERING_STRENGTH, check_strength


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--task", required=True, help="registered task name")
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--run", type=Path, help="run directory written by `ppsmm train`")
    who.add_argument("--method", choices=["base"], help="evaluate the base alone")
    who.add_argument("--policy", metavar="lerobot:PATH",
                     help="evaluate a policy lerobot-train saved (its pretrained_model folder; ACT, Diffusion, "
                          "SmolVLA, pi0, ...) through its own processors: lerobot:PATH[?vlm=DIR&tokenizer=DIR]")
    add_base_argument(parser, '; with --run: the base the run recorded')
    parser.add_argument("--allow-other-base", action="store_true",
                        help="steer a base other than the one the run was trained against")
    parser.add_argument("--episodes", type=int, required=True, help="episodes to run, seeds S..S+N-1")
    parser.add_argument("--seed-start", type=int, default=1000, help="episode i uses seed S+i (every method)")
    parser.add_argument("--out", type=Path, required=True, help="result JSON; episodes stream to OUT.jsonl")
    parser.add_argument("--restart", action="store_true", help="discard an earlier evaluation in --out")
    parser.add_argument("--gamma", type=float, default=DEFAULT_STEERING_STRENGTH, help="steering strength (PPS)")
    parser.add_argument("--steering-schedule", default="constant", metavar="SPEC",
                        help="gamma over denoising time: constant (the paper), interval:LOW,HIGH (steer only while "
                             "LOW <= k <= HIGH, k = 1 noise), ramp:LOW,HIGH")
    parser.add_argument("--num-envs", type=int, default=4, help="environments stepped in lockstep")
    parser.add_argument("--perturb-at", type=int, default=None, help="apply the task's perturbation at this step")
    parser.add_argument("--checkpoint", type=int, default=None, metavar="STEP",
                        help="with --run: the snapshot of this training step instead of the final weights")
    parser.add_argument("--diagnostic", default=None, metavar="NAME",
                        help="with --run: one of the method's diagnostic policies instead of the method, e.g. "
                             "task-proxy (PPS's task proxy alone)")
    parser.add_argument("--videos", type=int, default=0, metavar="K",
                        help="save mp4s of the first K episodes with every sensor stream (OUT-seed<S>.mp4)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="task option, e.g. --set num_phones=2")
    add_device_argument(parser)
    add_precision_argument(parser)
    add_config_arguments(parser, "eval")


def _base_spec(args: argparse.Namespace) -> str | None:
    """`--base`, else the base a `--run` recorded (`run.json`'s `base`: a folder still there, or a served or
    lerobot base), else the shipped one. Whichever it is, loading the run checks its fingerprint against the one
    the run was trained with (`run_record.check_loadable`), so another base is refused, never used silently."""
    if args.base is not None or args.run is None or not (args.run / "run.json").is_file():
        return args.base
    recorded = json.loads((args.run / "run.json").read_text()).get("base")
    if recorded is None or scheme_of(recorded) is not None or Path(recorded).is_dir():
        return recorded
    return None


def _check_args(args: argparse.Namespace) -> float:
    """Every argument checked before a base, a run or an environment is touched; returns gamma."""
    TASKS.get(args.task)
    try:
        gamma = check_strength(args.gamma)
    except ValueError as err:
        raise CommandError(f"--gamma: {err}") from err
    who = "--method base" if args.policy is None else "--policy"
    if check_schedule(args.steering_schedule) != "constant" and args.run is None:
        raise CommandError(f"--steering-schedule: needs --run (a steering method's run), got {who}")
    check_request(args.episodes, args.seed_start, args.out, args.num_envs, args.perturb_at)
    resolve_device(args.device)
    if args.videos < 0:
        raise CommandError(f"--videos: expected an integer >= 0, got {args.videos}")
    for flag, value in (("--checkpoint", args.checkpoint), ("--diagnostic", args.diagnostic)):
        if value is not None and args.run is None:
            raise CommandError(f"{flag}: needs --run (a trained run's snapshot or diagnostic), got {who}")
    if args.policy is not None:
        _check_policy_args(args)
    if args.checkpoint is not None and args.checkpoint < 1:
        raise CommandError(f"--checkpoint: expected a training step >= 1, got {args.checkpoint}")
    return gamma


def _check_policy_args(args: argparse.Namespace) -> None:
    """`--policy` evaluates a lerobot checkpoint by itself: no base, and the precision is the checkpoint's own."""
    if not is_lerobot_spec(args.policy):
        raise CommandError(f"--policy: expected lerobot:PATH (a folder lerobot-train saved), got {args.policy!r}")
    for flag, given in (("--base", args.base is not None), ("--allow-other-base", args.allow_other_base),
                        ("--allow-sighted-base", args.allow_sighted_base)):
        if given:
            raise CommandError(f"{flag}: a --policy runs without a base; expected no {flag}")
    if args.precision == "bf16":
        raise CommandError("--precision bf16: a lerobot --policy computes in its checkpoint's own precision; "
                           "expected fp32 or auto")


def run(args: argparse.Namespace) -> int:
    gamma = _check_args(args)
    with output_lock(args.out):
        return _run(args, gamma)


def _run(args: argparse.Namespace, gamma: float) -> int:
    overrides = parse_sets(args.sets)
    device = resolve_device(args.device)
    if args.policy is not None:
        return _run_policy(args, gamma, overrides, device)
    base = make_base(_base_spec(args), args.precision, device, allow_sighted_base=args.allow_sighted_base)
    movable = base.movable  # placed on --device by make_base; a served base runs where its server put it
    run_fingerprint = None
    if args.run is not None:
        # The run's networks follow a local base onto --device; beside a served base they are sent there (named
        # only where that is not the default, so a plugin method without a `device` option still loads).
        explicit = None if movable or device == base_device(base) else device
        policy, info = load_run(args.run, base, gamma, task=args.task, allow_other_base=args.allow_other_base,
                                steering_schedule=args.steering_schedule,
                                device=explicit, checkpoint=args.checkpoint, diagnostic=args.diagnostic)
        method, run_fingerprint = info["method"], info["fingerprint"]
    else:
        policy, method = BaseAlone(base, make_task(args.task, **overrides).instruction), "base"
    label = run_label(method, args.checkpoint, args.diagnostic)  # in the key: a snapshot's episodes never mix
    videos = _videos(args, label, _steered_gamma(args, method, gamma))
    result = evaluate(args.task, policy, label, args.episodes, args.seed_start, args.out, gamma, args.num_envs,
                      overrides, args.perturb_at, on_frame=videos if args.videos else None,
                      run_fingerprint=run_fingerprint, base_fingerprint=base_fingerprint(base), restart=args.restart,
                      rerun_seeds=videos.seeds,  # recorded episodes must actually run
                      steering_schedule=args.steering_schedule)
    _write_videos(args, videos, result)
    _print(args, method, gamma, result)
    return 0


def _run_policy(args: argparse.Namespace, gamma: float, overrides: dict, device) -> int:
    """`--policy lerobot:PATH`: its method is `lerobot:<type>` and the checkpoint's fingerprint keys the episodes
    (the key's `run`), so a changed checkpoint never resumes another's evaluation."""
    policy = load_for_task(args.policy, args.task, overrides, device)
    videos = _videos(args, policy.method, None)
    result = evaluate(args.task, policy, policy.method, args.episodes, args.seed_start, args.out, gamma,
                      args.num_envs, overrides, args.perturb_at, on_frame=videos if args.videos else None,
                      run_fingerprint=policy.fingerprint, restart=args.restart, rerun_seeds=videos.seeds,
                      record=policy.record())
    _write_videos(args, videos, result)
    _print(args, policy.method, gamma, result)
    return 0


def _videos(args: argparse.Namespace, label: str, gamma: float | None) -> EpisodeVideos:
    """The recorder of the first `--videos` episodes, titled with what this evaluation is."""
    seeds = range(args.seed_start, args.seed_start + min(args.videos, args.episodes))
    return EpisodeVideos(seeds, VideoTitle(args.task, label, gamma, args.steering_schedule))


def _write_videos(args: argparse.Namespace, videos: EpisodeVideos, result: dict) -> None:
    """`OUT-seed<S>.mp4` per recorded episode, its outcome from the evaluation's rows."""
    for path in videos.write(lambda seed: args.out.with_name(f"{args.out.stem}-seed{seed}.mp4"),
                             result["per_episode"]):
        print(f"video: {path}")


def _steered_gamma(args: argparse.Namespace, method: str, gamma: float) -> float | None:
    """`gamma` where it acts (a steering method, not one of its diagnostics), else None."""
    steers = (method in METHODS and args.diagnostic is None
              and getattr(METHODS.get(method), "uses_steering_strength", False))
    return gamma if steers else None


def _print(args: argparse.Namespace, method: str, gamma: float, result: dict) -> None:
    if result["rows_ignored"]:
        print(f"note: {result['rows_ignored']} rows of {args.out.with_suffix('.jsonl')} failed validation "
              "(edited or damaged) and were run again")
    lo, hi = result["ci95"]
    steered = "" if _steered_gamma(args, method, gamma) is None else f" (gamma {gamma})"
    label = run_label(method, args.checkpoint, args.diagnostic)
    print(f"{args.task} {label}{steered}: {result['successes']}/{result['episodes']} = "
          f"{100 * result['success_rate']:.0f}% [95% CI {100 * lo:.0f}-{100 * hi:.0f}%] -> {args.out}")
