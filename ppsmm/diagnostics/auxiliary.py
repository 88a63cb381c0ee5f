"""Would an auxiliary target teach PPS's task proxy where the ringing phone is? Stage 2 again, with one added loss.

The audio ceiling (`tasks.audio_ceiling`) and the probe (`ppsmm.diagnostics.probe`) say the first audio window
names the ringing phone and the proxy's tokens carry much of it, yet the task proxy's first chunk heads there on
~60% of seeds. This retrains stage 2 from a finished PPS run's reference with the bench's recipe (a copy of the
reference, flow matching on the demos with the proxies' augmentation, the task stage's peak lr, batch 64, seed 0)
plus `weight * |head(tokens) - target|^2`: a linear head on the flattened audio tokens predicts where the ringing
phone is from the gripper, `(x, y)` in the table's axes (its start position less the frame's gripper position,
standardised over the frames). The datasets do not store the phone's position; the seeds they record regenerate
it (`privileged_state()["target"]` after `reset(seed)`). The head is dropped after training: the task proxy acts
as any other. `--weight 0` is the same code with no auxiliary term, the control.

Measured on the bench's seeds (1000..): the task proxy alone, PPS with the run's reference at each `--gammas`, and
the probe of the new task proxy's tokens.

    python -m ppsmm.diagnostics.auxiliary --run RUN --data DATA --steps 5000 --weight 1.0 --out OUT
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ppsmm.augment import DEFAULT_AUGMENTATION
from ppsmm.checkpoint import read_json, write_json
from ppsmm.data import DemoData
from ppsmm.diagnostics.probe import token_groups
from ppsmm.envs import make_task
from ppsmm.methods.shared import AuxiliaryLoss, copy_proxy, flow_matching_loss
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy
from ppsmm.policy_io import load_policy, save_policy
from ppsmm.training import TrainConfig, train
from ppsmm.versioning import commit_at_start

EE_KEY = "state/ee"
STAGE = "task"  # the stage whose peak lr the retrained task proxy uses (TrainConfig.stage_lr)


def episode_targets(data: DemoData) -> np.ndarray:
    """`(E, 2)` the ringing phone's table position at the start of each demo episode, from the seed it recorded."""
    task, overrides = data.meta["task"], dict(data.meta.get("task_overrides", {}))
    targets = []
    for number, episode in enumerate(data.meta["episodes"]):
        if episode.get("seed") is None:
            raise ValueError(f"episode {number}: expected the seed it was collected with, got none; the target "
                             f"cannot be regenerated")
        env = make_task(task, **overrides)
        try:
            env.reset(seed=int(episode["seed"]))
            state = env.privileged_state()
        finally:
            env.close()
        if "target" not in state:
            raise ValueError(f"task {task!r}: expected a 'target' in its privileged state, got {sorted(state)}")
        targets.append(np.asarray(state["target"], np.float64)[:2])
    return np.stack(targets)


class HeadedProxy(nn.Module):
    """The task proxy being trained plus a linear head on its audio tokens `(T_audio * D) -> 2` (trained with it).

    Audio tokens only: the 50 demo layouts are told apart by their pictures, so a head on every token may fit the
    50 targets without the audio (tried first: the position loss on all tokens fell from 1.9 to 0.03 within 400
    steps), teaching the audio encoder nothing."""

    def __init__(self, policy: FlowPolicy):
        super().__init__()
        self.audio = token_groups(policy)["audio"]
        self.policy = policy
        self.head = nn.Linear(len(self.audio) * policy.obs_encoder.token_dim, 2)

    def predict(self, cond: torch.Tensor) -> torch.Tensor:
        """Conditioning `(B, T, D)` -> standardised position `(B, 2)`."""
        return self.head(cond[:, self.audio].float().flatten(1))


def frame_targets(data: DemoData) -> np.ndarray:
    """`(N, 2)` per frame: the ringing phone's start position less the gripper's `(x, y)` (`state/ee[:2]`).

    Relative to the gripper because the microphones ride on it: what they hear is where the source is from them,
    and the same absolute position sounds different from each gripper pose. The phone's start position stands for
    its position until it is grasped; after that the phone moves with the gripper and the target is only rough."""
    if EE_KEY not in data.obs:
        raise ValueError(f"data: expected a {EE_KEY!r} observation (the gripper's position), got {sorted(data.obs)}")
    episode_of = np.repeat(np.arange(data.num_episodes), np.diff(data.episode_bounds, axis=1)[:, 0])
    return episode_targets(data)[episode_of] - data.obs[EE_KEY][:, :2].astype(np.float64)


def position_loss(model: HeadedProxy, data: DemoData, weight: float) -> AuxiliaryLoss:
    """`weight * mean |head(cond) - z|^2`, z the frame's `frame_targets` standardised over the frames."""
    targets = frame_targets(data)
    z_frames = torch.as_tensor((targets - targets.mean(0)) / (targets.std(0) + 1e-9), dtype=torch.float32)

    def loss(idx: np.ndarray, cond: torch.Tensor) -> torch.Tensor:
        pred = model.predict(cond)
        return weight * ((pred - z_frames[torch.from_numpy(idx)].to(pred.device)) ** 2).sum(1).mean()

    return loss


def retrain_task_proxy(reference: FlowPolicy, data: DemoData, normalizer: ActionNormalizer, steps: int,
                       weight: float, out: Path) -> FlowPolicy:
    """Stage 2 from `reference` with the position loss at `weight` (resumable in `out/task`); the saved task proxy."""
    model_dir = out / STAGE / "model"
    if not (model_dir / "config.json").exists():
        torch.manual_seed(0)
        model = HeadedProxy(copy_proxy(reference))
        extra = position_loss(model, data, weight) if weight > 0 else None
        loss = flow_matching_loss(model.policy, data, 64, normalizer, augmentation=DEFAULT_AUGMENTATION,
                                  auxiliary=extra)
        cfg = TrainConfig(steps=steps, seed=0).for_stage(STAGE)
        progress = train(model, loss, cfg, out / STAGE, desc=f"task+aux{weight:g}")
        save_policy(model_dir, model.policy, normalizer, {"stage": STAGE, "final_loss": progress["final_loss"],
                                                          "auxiliary_weight": weight})
    return load_policy(model_dir)[0].eval()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a finished Phone PPS run (its reference is the start)")
    p.add_argument("--data", type=Path, required=True, help="the demos the run was trained on")
    p.add_argument("--steps", type=int, default=5000, help="stage-2 steps (default 5000)")
    p.add_argument("--weight", type=float, default=1.0, help="weight of the position loss; 0: the control")
    p.add_argument("--gammas", default="0.4,1.0", help="steering strengths for PPS (comma list)")
    p.add_argument("--episodes", type=int, default=100, help="closed-loop episodes on seeds 1000.. (default 100)")
    p.add_argument("--probe-seeds", default="2000:2200", help="START:STOP, seeds the probe is fitted on")
    p.add_argument("--base", default=None, help="base checkpoint or ws:// address (default: the shipped base)")
    p.add_argument("--out", type=Path, required=True, help="folder for the task proxy and results.json (resumable)")
    args = p.parse_args(argv)
    commit = commit_at_start()
    if args.weight < 0 or args.steps < 1:
        p.error(f"--weight must be >= 0 and --steps >= 1, got {args.weight} and {args.steps}")
    try:
        gammas = [float(g) for g in args.gammas.split(",") if g.strip()]
    except ValueError:
        p.error(f"--gammas: expected a comma list of numbers, got {args.gammas!r}")
    from ppsmm.bases import make_base
    from ppsmm.data import load_dataset
    from ppsmm.diagnostics.probe import run_probe, seed_range
    from ppsmm.diagnostics.sensitivity import networks, run_method
    from ppsmm.diagnostics.stage2 import closed_loop
    from ppsmm.methods.pps.policy import Steered
    from ppsmm.methods.shared import ProxyAlone

    probe_seeds = seed_range(args.probe_seeds, "--probe-seeds")
    torch.set_num_threads(1)
    try:
        if run_method(args.run) != "pps":
            p.error(f"--run: expected a PPS run, got {args.run}")
    except ValueError as exc:
        p.error(str(exc))
    base, data = make_base(args.base), load_dataset(args.data)
    reference = networks(args.run, "pps", base)["reference"]
    setup = {"run": str(args.run), "data": str(args.data), "steps": args.steps, "weight": args.weight,
             "base": base.fingerprint()}
    args.out.mkdir(parents=True, exist_ok=True)
    if (args.out / "setup.json").exists() and read_json(args.out / "setup.json") != json.loads(json.dumps(setup)):
        p.error(f"--out: {args.out} holds another setup ({args.out / 'setup.json'}); use a new folder")
    write_json(args.out / "setup.json", setup)
    task = retrain_task_proxy(reference, data, base.normalizer, args.steps, args.weight, args.out)
    path = args.out / "results.json"
    results: dict[str, Any] = read_json(path) if path.exists() else {}
    results.update(setup=setup, commit=results.get("commit", commit))
    seeds = range(1000, 1000 + args.episodes)
    key = {"diagnostic": "auxiliary", **setup}
    results.setdefault("alone", closed_loop(ProxyAlone(task, base.normalizer), args.out / "alone.jsonl",
                                            {**key, "policy": "alone"}, seeds))
    for gamma in gammas:
        steered = Steered(base, data.instruction, task, reference, gamma)
        results.setdefault(f"pps@{gamma:g}", closed_loop(steered, args.out / f"pps-{gamma:g}.jsonl",
                                                          {**key, "policy": "pps", "gamma": gamma}, seeds))
        write_json(path, results)
    results.setdefault("probe", run_probe({"task_proxy": task}, probe_seeds, seeds))
    write_json(path, results)
    print(json.dumps({k: v for k, v in results.items() if k != "probe"}, indent=1))
    print("probe:", {g: f"{r['right']}/{r['rows']}" for g, r in results["probe"]["networks"]["task_proxy"].items()})


if __name__ == "__main__":
    main()
