"""Stage-2 diagnostics on Phone: does the task proxy learn the new sensor, and how much of it does steering pass on?

One reference proxy (stage 1) is trained once; stage-2 variants start from it and a Specialist from scratch is the
control. Each is measured by
- audio sensitivity: the first clean chunk for the same RGB and state with each phone ringing in turn, 16 noises
  each; variance between ringing phones of the per-phone mean chunk over the mean variance between noises, averaged
  over 12 seeds (2000-2011, not demo seeds);
- closed loop, the proxy alone: successes, lifts (a clean success is a right first lift; any episode that lifted a
  silent phone a wrong one) and the pick rate right / lifts;
- with `--steer G,...`: PPS (the shared reference and the variant's task proxy) at each steering strength.

    python -m ppsmm.diagnostics.stage2 --data data/phone --out runs/stage2 --steps 1000 --variants copy,copy-aug
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ppsmm import flow
from ppsmm.augment import DEFAULT_AUGMENTATION, NO_AUGMENTATION, AugmentConfig
from ppsmm.checkpoint import read_json, write_json
from ppsmm.episode_log import EpisodeLog
from ppsmm.evaluation import chunk_noise, count_outcomes, run_episodes
from ppsmm.methods.context import DEFAULT_PROXY
from ppsmm.methods.pps.policy import Steered
from ppsmm.methods.pps.recipes import TaskStageConfig, anchored, apply_recipe, new_sensor_keys
from ppsmm.methods.pps.stages import base_trajectories, distillation_loss
from ppsmm.methods.shared import ProxyAlone, build_proxy, copy_proxy, flow_matching_loss, trained_parameters
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy
from ppsmm.overrides import apply_all, parse_sets
from ppsmm.policies import ChunkPolicy
from ppsmm.policy_io import load_policy, save_policy
from ppsmm.registry import TASKS
from ppsmm.specs import SpecError
from ppsmm.training import TrainConfig, train
from ppsmm.vector_env import VectorTask

EVAL_SEEDS = range(1000, 1100)
VALIDATION_SEED_START = 3000  # validation layouts: disjoint from the demos (0-49) and the evaluation seeds (1000-)
SENSITIVITY_SEEDS = range(2000, 2012)


@dataclass(frozen=True)
class Variant:
    """A stage-2 recipe: start from the reference (`copy`) or from scratch, learning-rate factor, augmentation, and
    PPS's own recipe switches (`pps.task.recipe`, `.anchor`, `.rank`: `ppsmm.methods.pps.recipes`)."""

    init: str = "copy"
    lr_factor: float = 1.0
    augment: AugmentConfig = NO_AUGMENTATION
    recipe: str = "full"
    anchor: float = 0.0
    rank: int = TaskStageConfig.rank

    @property
    def task_stage(self) -> TaskStageConfig:
        return TaskStageConfig(recipe=self.recipe, anchor=self.anchor, rank=self.rank)


VARIANTS = {
    "copy": Variant(),  # the reference's learning rate (lr3-aug is stage 2 as the 20k bench ran it)
    "copy-aug": Variant(augment=DEFAULT_AUGMENTATION),
    "lr3": Variant(lr_factor=3.0),
    "lr3-aug": Variant(lr_factor=3.0, augment=DEFAULT_AUGMENTATION),
    # The task proxy kept near the reference (issue: the residual must carry only what the new sensor adds).
    "pathway-aug": Variant(lr_factor=3.0, augment=DEFAULT_AUGMENTATION, recipe="pathway"),
    "anchor0.01-aug": Variant(lr_factor=3.0, augment=DEFAULT_AUGMENTATION, anchor=0.01),
    "anchor0.1-aug": Variant(lr_factor=3.0, augment=DEFAULT_AUGMENTATION, anchor=0.1),
    # Between the two: the expert may move, along 8 (32) directions per linear map (`pps.task.recipe=lowrank`).
    "lowrank-aug": Variant(lr_factor=3.0, augment=DEFAULT_AUGMENTATION, recipe="lowrank"),
    "lowrank32-aug": Variant(lr_factor=3.0, augment=DEFAULT_AUGMENTATION, recipe="lowrank", rank=32),
    "specialist": Variant(init="scratch"),
    "specialist-aug": Variant(init="scratch", augment=DEFAULT_AUGMENTATION),
    "specialist-lr3": Variant(init="scratch", lr_factor=3.0),
}


def audio_sensitivity(policy: FlowPolicy, seeds=SENSITIVITY_SEEDS, noises: int = 16, phones: int = 3) -> float:
    """Spread of the first clean chunk between ringing phones over its spread between noises (same RGB, state)."""
    return audio_sensitivity_parts(policy, seeds, noises, phones)["ratio"]


def audio_sensitivity_parts(policy: FlowPolicy, seeds=SENSITIVITY_SEEDS, noises: int = 16,
                            phones: int = 3) -> dict[str, float]:
    """`ratio` (as `audio_sensitivity`) and its parts averaged over seeds: `between_phones` (variance of the
    per-phone mean chunk) and `between_noises` (mean variance over noises). The parts tell a proxy whose chunk
    follows the ringing phone more from one whose chunks merely stopped depending on the noise."""
    ratios, between, within = [], [], []
    for seed in seeds:
        chunks, variants = [], TASKS.get("phone").ringing_variants(seed)
        if phones > len(variants):
            raise SpecError(f"phones: expected at most the task's {len(variants)}, got {phones}")
        for obs, _ in variants[:phones]:
            batch = {k: torch.as_tensor(np.repeat(v[None], noises, 0)) for k, v in obs.items()
                     if k in policy.obs_encoder.keys}
            noise = torch.stack([chunk_noise(seed + 97 * j, 0, policy.action_spec.horizon, policy.action_spec.dim)
                                 for j in range(noises)])
            with torch.no_grad():
                cond = policy.condition(batch)
                chunks.append(flow.sample(lambda x, k: policy.velocity(x, k, cond), noise,
                                          policy.schedule.denoising_steps).float().numpy())
        c = np.stack(chunks)  # (phones, noises, H, A)
        between.append(float(c.mean(1).var(0).mean()))
        within.append(float(c.var(1).mean()))
        ratios.append(between[-1] / max(within[-1], 1e-12))
    return {"ratio": float(np.mean(ratios)), "between_phones": float(np.mean(between)),
            "between_noises": float(np.mean(within))}


def closed_loop(policy: ChunkPolicy, out: Path, key: dict, seeds=EVAL_SEEDS, num_envs: int = 4,
                task: str = "phone") -> dict:
    """Episodes of `task` on `seeds` (resumable in `out`, keyed by `key`): successes and outcomes; on Phone the
    lifts and the share of lifts that were the ringing phone, on Marble the episodes with a marble in the cup."""
    with VectorTask(task, {}, num_envs) as pool:
        rows = run_episodes(pool, policy, list(seeds), pool.num_envs, EpisodeLog(out, key), desc=out.stem)
    outcomes = count_outcomes(rows)
    result = {"episodes": len(rows), "success": sum(r["success"] for r in rows), "outcomes": outcomes}
    if task == "marble":
        none = sum(v for k, v in outcomes.items() if k.startswith("0 of"))
        return {**result, "placed_any": len(rows) - none}
    right = outcomes.get("success", 0)
    wrong = sum(v for k, v in outcomes.items() if "silent" in k)
    return {**result, "lifted": right + wrong, "pick_rate": right / max(right + wrong, 1)}


def _train_stage(policy: FlowPolicy, loss, cfg: TrainConfig, out: Path, normalizer: ActionNormalizer) -> FlowPolicy:
    if not (out / "model" / "config.json").exists():
        progress = train(policy, loss, cfg, out, desc=out.name)
        save_policy(out / "model", policy, normalizer, {"stage": out.name, "final_loss": progress["final_loss"],
                                                        "trainable_parameters": trained_parameters(policy)})
    return load_policy(out / "model")[0]


def _variant_policy(name: str, reference: FlowPolicy, ctx: dict) -> FlowPolicy:
    v, cfg = VARIANTS[name], ctx["cfg"]
    torch.manual_seed(1)
    start = build_proxy(ctx["specs"], ctx["base"], ctx["proxy"], name) if v.init == "scratch" \
        else copy_proxy(reference)
    new_keys = new_sensor_keys(ctx["specs"], ctx["base"].sensor_specs)
    start = apply_recipe(start, v.task_stage, new_keys)
    loss = anchored(flow_matching_loss(start, ctx["data"], cfg.batch_size, ctx["normalizer"], augmentation=v.augment),
                    start, reference, v.anchor)
    stage_cfg = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, seed=cfg.seed, lr=cfg.lr * v.lr_factor)
    return _train_stage(start, loss, stage_cfg, ctx["out"] / name, ctx["normalizer"])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="Phone demos written by `ppsmm collect`")
    p.add_argument("--out", type=Path, required=True, help="folder for the proxies and results.json (resumable)")
    p.add_argument("--steps", type=int, default=1000, help="steps per stage (default 1000)")
    p.add_argument("--variants", default="copy,copy-aug,lr3-aug,specialist",
                   help=f"comma-separated, from {', '.join(VARIANTS)}")
    p.add_argument("--steer", default="", help="steering strengths for PPS with each variant, e.g. 0.4,1.0")
    p.add_argument("--audio-tokens", action="store_true",
                   help="proxies read the audio as an 8 x 4 grid of tokens instead of one pooled feature")
    p.add_argument("--episodes", type=int, default=100, help="closed-loop episodes (default 100)")
    p.add_argument("--seed-start", type=int, default=VALIDATION_SEED_START,
                   help=f"first closed-loop seed (default {VALIDATION_SEED_START}, the validation layouts: recipes "
                        "are compared there, never on the evaluation seeds 1000..)")
    p.add_argument("--base", default=None, help="base: checkpoint folder or ws://HOST:PORT (default: shipped)")
    p.add_argument("--task", default="phone", choices=("phone", "marble"),
                   help="the demos' task (default: phone; the audio sensitivity is measured on Phone only)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="proxy override for every proxy, e.g. proxy.encoder_kwargs.rgb/front.backbone=suite/front")
    args = p.parse_args(argv)
    unknown = [name for name in args.variants.split(",") if name not in VARIANTS]
    if unknown:
        raise ValueError(f"--variants: expected names from {', '.join(VARIANTS)}, got {', '.join(unknown)}")
    torch.set_num_threads(1)
    from ppsmm.bases import make_base
    from ppsmm.data import load_dataset

    data, base = load_dataset(args.data), make_base(args.base)
    normalizer = base.normalizer
    proxy = dataclasses.replace(DEFAULT_PROXY, encoder_kwargs={**DEFAULT_PROXY.encoder_kwargs, "audio": {"tokens": True}}) \
        if args.audio_tokens else DEFAULT_PROXY
    proxy = apply_all({"proxy": proxy}, parse_sets(args.sets))["proxy"]
    sensitivity = audio_sensitivity if args.task == "phone" else (lambda policy: None)
    ctx = {"data": data, "base": base, "normalizer": normalizer, "specs": dict(data.sensor_specs), "out": args.out,
           "cfg": TrainConfig(steps=args.steps, seed=0), "proxy": proxy}
    args.out.mkdir(parents=True, exist_ok=True)
    setup = {"task": args.task, "data": str(args.data), "steps": args.steps, "proxy": proxy.to_dict(),
             "base": base.fingerprint()}
    if (args.out / "setup.json").exists() and read_json(args.out / "setup.json") != json.loads(json.dumps(setup)):
        raise ValueError(f"{args.out} holds stages of another setup ({args.out / 'setup.json'}); use a new --out")
    write_json(args.out / "setup.json", setup)
    traj = base_trajectories(base, data, args.out / "base_trajectories.safetensors", 0)
    torch.manual_seed(0)
    first = build_proxy(ctx["specs"], base, proxy, "reference_proxy")
    reference = _train_stage(first, distillation_loss(first, data, traj, ctx["cfg"].batch_size), ctx["cfg"],
                             args.out / "reference", normalizer)
    path = args.out / "results.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    results.setdefault("reference", {"sensitivity": sensitivity(reference)})
    for name in args.variants.split(","):
        policy = _variant_policy(name, reference, ctx)
        entry = results.setdefault(name, {})
        meta = read_json(args.out / name / "model" / "config.json")["meta"]  # None below: saved before the count
        entry.setdefault("trainable_parameters", meta.get("trainable_parameters"))
        entry.setdefault("sensitivity", sensitivity(policy))
        seeds = range(args.seed_start, args.seed_start + args.episodes)
        key = {"diagnostic": "stage2", "variant": name, "steps": args.steps, "data": str(args.data),
               "task": args.task, "proxy": proxy.to_dict(), "seed_start": args.seed_start}
        entry.setdefault("alone", closed_loop(ProxyAlone(policy, normalizer), args.out / name / "alone.jsonl",
                                              {**key, "policy": "alone"}, seeds, task=args.task))
        for gamma in [float(g) for g in args.steer.split(",") if g]:
            steered = Steered(base, data.instruction, policy, reference, gamma)
            entry.setdefault(f"pps@{gamma}", closed_loop(steered, args.out / name / f"pps-{gamma}.jsonl",
                                                         {**key, "policy": "pps", "gamma": gamma}, seeds,
                                                         task=args.task))
        print(name, json.dumps(entry), flush=True)
        write_json(path, results)


if __name__ == "__main__":
    main()
