"""`ppsmm demo`: the main job for a newcomer, on defaults, in minutes on a laptop CPU.

On Phone (three identical phones, one rings; only the proxies hear it): collect 50 scripted demos, train the two
PPS proxies against the shipped RGB-only base, evaluate the base alone and PPS on the same seeds, print the table,
and save a bar chart and a short video of a PPS episode with every sensor stream.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from ppsmm.commands.options import (add_base_argument, add_config_arguments, add_log_argument, add_precision_argument,
                                    check_schedule)
from ppsmm.curves import check_log
from ppsmm.precision import resolve_precision
from ppsmm.methods import run_record
from ppsmm.bases import make_base
from ppsmm.collection import collect
from ppsmm.evaluation import evaluate
from ppsmm.data import load_dataset
from ppsmm.methods import RunContext, load_run, train_run
from ppsmm.methods.common import create_method
from ppsmm.methods.comparison import PRIMARY as METHOD  # the demo: the comparison's method against the base
from ppsmm.policies import BaseAlone
from ppsmm.methods.pps.recipes import RECIPES
from ppsmm.plots.figures import success_bars
from ppsmm.plots.video import EpisodeVideos, VideoTitle
from ppsmm.steering import check_strength
from ppsmm.training import TrainConfig
from ppsmm.versioning import commit_at_start


# The demo's recipe, chosen on the validation seeds 3000-3099 by the one rule (the best success; ties: the cheaper)
# among what was measured there (results/recipe-validation): 1,000 steps per stage beat 5,000 for every variant;
# the low-rank task delta (`pps.task.recipe=lowrank`) steering with gamma 2 at every step, 74%, beat the full
# fine-tune at gamma 2 (68%, also 68% with `interval:0.5,1`), gamma 1 (64-66%), gamma 0.4 (49%) and the base (38%).
# The paper's rule is `--preset paper` (20,000 steps, the full fine-tune, gamma 0.4 at every step).
DEMO_STEPS, DEMO_GAMMA, DEMO_SCHEDULE, DEMO_RECIPE = 1000, 2.0, "constant", "lowrank"


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="work directory (resumable)")
    parser.add_argument("--task", default="phone", help="cross-modality task (phone or marble)")
    add_base_argument(parser)
    parser.add_argument("--demos", type=int, default=50, help="scripted Phone demos to collect")
    parser.add_argument("--steps", type=int, default=DEMO_STEPS, help="gradient steps per PPS stage")
    parser.add_argument("--episodes", type=int, default=50, help="evaluation episodes per method")
    parser.add_argument("--gamma", type=float, default=DEMO_GAMMA, help="steering strength")
    parser.add_argument("--recipe", default=DEMO_RECIPE, choices=RECIPES,
                        help="stage 2's recipe (`pps.task.recipe`; full is the paper's fine-tune)")
    parser.add_argument("--steering-schedule", default=DEMO_SCHEDULE, metavar="SPEC",
                        help="gamma over denoising time (`ppsmm eval --help`; constant is the paper's rule)")
    add_precision_argument(parser)
    add_log_argument(parser, "OUT/runs/<task>-pps")
    add_config_arguments(parser, "demo")


def run(args: argparse.Namespace) -> int:
    start = time.time()
    check_strength(args.gamma)
    check_schedule(args.steering_schedule)  # a bad schedule fails here, not after training
    check_log(args.log)  # as does a missing tensorboard package
    # before any work: a missing base or server is a one-line error
    base = make_base(args.base, args.precision, allow_sighted_base=args.allow_sighted_base)
    out = args.out
    data_dir, run_dir = out / "data" / args.task, out / "runs" / f"{args.task}-pps"
    if not data_dir.exists():
        print(collect(args.task, args.demos, data_dir, seed=0, command="ppsmm demo").line())
    data = load_dataset(data_dir)
    if not run_record.is_done(run_dir):
        ctx = RunContext(task=args.task, data=data, base=base, run_dir=run_dir, log=args.log,
                         train=TrainConfig(steps=args.steps, bf16=resolve_precision(args.precision)))
        train_run(METHOD, ctx, {"instruction": data.instruction, "data": str(data_dir), "base": base.source,
                               "command": "ppsmm demo", "commit": commit_at_start()},
                  method=create_method(METHOD, {"task.recipe": args.recipe}))
    pps, _ = load_run(run_dir, base, args.gamma, task=args.task, steering_schedule=args.steering_schedule)
    seeds_from = 1000
    results = []
    for method, policy in (("base", BaseAlone(base, data.instruction)), (METHOD, pps)):
        steered = method == METHOD
        schedule = args.steering_schedule if steered else "constant"
        video = EpisodeVideos([seeds_from] if steered else [],
                              VideoTitle(args.task, method, args.gamma if steered else None, schedule))
        results.append(evaluate(args.task, policy, method, args.episodes, seeds_from, out / "eval" / f"{method}.json",
                                args.gamma, num_envs=8, on_frame=video, steering_schedule=schedule))
        video.write(lambda seed: out / f"{args.task}-pps-episode.mp4", results[-1]["per_episode"])
    steering = f"gamma {args.gamma:g}" + ("" if args.steering_schedule == "constant" else f", {args.steering_schedule}")
    success_bars(results, f"{args.task}: base vs PPS ({steering}), seeds {seeds_from}+", out / "demo.png")
    _print_table(args.task, results)
    print(f"figure: {out / 'demo.png'}  video: {out / f'{args.task}-pps-episode.mp4'}  "
          f"total {time.time() - start:.0f} s")
    return 0


def _print_table(task: str, results: list[dict]) -> None:
    print(f"\n{'task':<8} {'method':<8} {'success':>8}  95% CI")
    for r in results:
        lo, hi = r["ci95"]
        print(f"{task:<8} {r['method']:<8} {100 * r['success_rate']:>7.0f}%  [{100 * lo:.0f}, {100 * hi:.0f}]"
              f"  ({r['successes']}/{r['episodes']})")
