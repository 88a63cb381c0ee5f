"""The shipped base's model card: how it was made and what it measures (success per task, chunk latency)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ppsmm.bases.factory import make_base
from ppsmm.bases.latency import chunk_times_ms
from ppsmm.checkpoint import read_json, write_json
from ppsmm.envs import make_task
from ppsmm.evaluation import count_outcomes
from ppsmm.policies import BaseAlone

EVAL_SEED_START = 1000  # the same seeds every method is evaluated on


def evaluate_base(model_dir: Path, task_names: Sequence[str], episodes: int, num_envs: int = 8) -> dict[str, dict]:
    """Success of the base alone on each task (resumable per task through its JSONL)."""
    from ppsmm.evaluation import evaluate

    base = make_base(model_dir)
    results = {}
    for name in task_names:
        out = model_dir / "eval" / f"{name}.json"
        if out.exists() and read_json(out)["episodes"] == episodes:
            results[name] = read_json(out)
            continue
        policy = BaseAlone(base, make_task(name).instruction)
        results[name] = evaluate(name, policy, "base", episodes, EVAL_SEED_START, out, 0.0, num_envs)
    return results


def measure_latency(model_dir: Path, chunks: int = 20) -> dict[str, dict[str, float]]:
    """Chunk latency (1 encode + 10 denoising steps) at batch 1 and 100, bf16 autocast, p50/p99 in ms."""
    base = make_base(model_dir)
    out = {}
    for batch in (1, 100):
        t = chunk_times_ms(base, batch, chunks)
        out[f"batch_{batch}"] = {"p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99))}
    return out


def outcome_summary(result: dict) -> str:
    """'label n, label n' from an evaluation's per-episode outcome labels, most frequent first."""
    counts = count_outcomes(result.get("per_episode", []))
    return ", ".join(f"{label} {n}" for label, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def write_card(model_dir: Path, results: dict[str, dict], latency: dict) -> Path:
    meta = read_json(model_dir / "pretrain.json")
    expert = read_json(model_dir / "config.json")["policy"]["expert"]
    write_json(model_dir / "base_eval.json", {"success": {k: {f: v[f] for f in ("success_rate", "ci95",
                                                                                 "episodes", "seed_start")}
                                                          for k, v in results.items()}, "latency": latency})
    rows = "\n".join(f"| {name} | {100 * r['success_rate']:.0f}% | {100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f}%"
                     f" | {r['episodes']} | {outcome_summary(r)} |" for name, r in results.items())
    lat = "\n".join(f"| {b.replace('batch_', '')} | {v['p50_ms']:.1f} | {v['p99_ms']:.1f} |" for b, v in latency.items())
    text = f"""# Model card: a ppsmm base

A small RGB-only flow-matching VLA: two GroupNorm conv encoders (`rgb/front`, `rgb/wrist`, 64 px), a state MLP,
a frozen MiniLM instruction token and a {expert['depth']}-layer, {expert['width']}-wide transformer action expert predicting the velocity of a
15-step chunk of (dx, dy, dz, grip) actions; {meta['parameters'] / 1e6:.2f}M parameters, stored in bf16.
It never sees depth, point clouds or audio.

- Command: `{meta['command']}`
- Commit: `{meta['commit']}`
- Data: {meta['episodes_per_task']} scripted episodes per task (with perturbation/recovery episodes) of
  {', '.join(meta['tasks'])}; {meta['frames']} frames.
- Training: {meta['steps']} steps, batch {meta['batch_size']}, AdamW, bf16 autocast, flow matching with
  Beta(1.5, 1) times; wall time {meta['train_seconds'] / 60:.0f} min on 2 CPU cores; final loss {meta['final_loss']:.4f}.

## Success of the base alone (seeds {EVAL_SEED_START}+, Wilson 95% intervals)

| task | success | 95% CI | episodes | how the episodes ended |
|---|---|---|---|---|
{rows}

## Chunk latency (one encode + 10 Euler steps, bf16 autocast, 2 CPU threads)

| batch | p50 ms | p99 ms |
|---|---|---|
{lat}
"""
    path = model_dir / "MODEL_CARD.md"
    path.write_text(text)
    return path
