"""How well could anything tell which phone rings from the first observation? The audio's own ceiling on Phone.

Part of the test bed (it reads the Phone task's microphone model), not of the core. A learned proxy's first chunk
heads for the ringing phone on 60-70% of new seeds (`ppsmm.diagnostics.first_chunk`), a privileged one on all of
them. This diagnostic asks whether the first observation even holds the answer, with no learning: for each
seed it renders, noise-free, what the microphones would hear if each phone in turn were the ringing one (the same
physical model, the phones' true positions, the gripper's true microphones) and picks the candidate nearest the
observed window under four feature sets:

- `waveform`: squared error of the raw samples, which is the maximum-likelihood choice under the task's white
  Gaussian microphone noise (level, time of flight and phase all count): the ceiling of any decoder;
- `log_mel`: squared error of the audio encoder's own front end (`encoders.audio`: per-microphone log-mel
  spectrogram, its fixed dB normalisation), i.e. what survives into a learned proxy;
- `mel_levels`: per-microphone total mel power in dB, from the same front end before its log (two numbers: does
  the encoder's input keep the answer when the comparison is not swamped by noise-floor bins?);
- `levels`: per-microphone RMS level of the raw samples in dB (range and the cardioids' left/right difference).

Each rule's share of seeds on the ringing phone says whether the limit is the sensor (all rules near chance), the
front end (waveform high, log-mel low) or the learning (both high, the proxies far below).

    python -m tasks.audio_ceiling --episodes 100 --seed-start 1000 [--position-noise-cm 2]
        [--first-chunk results/bench/stages/first-chunk__phone.json] --out F.json
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from tasks import scene
from tasks.audio import AudioSimulator

RULES = ("waveform", "log_mel", "mel_levels", "levels")


def _features(rule: str) -> Callable[[np.ndarray], np.ndarray]:
    """`(M, T)` window -> the feature vector a rule compares."""
    if rule == "waveform":
        return lambda w: w.reshape(-1).astype(np.float64)
    if rule == "log_mel":
        from encoders.audio import log_mel

        return lambda w: log_mel(torch.from_numpy(np.ascontiguousarray(w))).reshape(-1).double().numpy()
    if rule == "mel_levels":
        from encoders.audio import mel_spectrogram

        return lambda w: 10.0 * np.log10(mel_spectrogram(torch.from_numpy(np.ascontiguousarray(w)))
                                         .double().sum(dim=(-2, -1)).numpy() + 1e-20)
    if rule == "levels":
        return lambda w: 10.0 * np.log10(np.mean(w.astype(np.float64) ** 2, axis=-1) + 1e-20)
    raise ValueError(f"rule must be one of {RULES}, got {rule!r}")


def candidate_windows(env: Any, noise: bool, position_noise: float = 0.0,
                      rng: np.random.Generator | None = None) -> tuple[list[str], np.ndarray]:
    """(phone names, `(N, M, T)` windows the microphones would hear now if phone n rang), from a reset Phone env.

    `noise`: add the task's background noise (an independent draw), so a log feature sees the same noise floor as
    an observation; without it the windows are the exact expected signal. `position_noise`: std (m) of an error
    added to each phone's x and y (`rng`), a decoder that knows where the phones are only as well as vision might.
    """
    config = env.config.audio if noise else dataclasses.replace(env.config.audio, noise_std=0.0)
    sim = AudioSimulator(config, np.random.default_rng([env.seed, 99]))
    mic_pos, mic_axis = env.gripper.mics(env.data)
    names = sorted(env.objects)
    t = float(env.data.time)
    windows = []
    for n in names:
        pos = np.array(env.objects[n].pos(env.data), np.float64)
        if position_noise > 0:
            pos[:2] += (rng or np.random.default_rng(0)).normal(0.0, position_noise, 2)
        windows.append(sim.window(t, pos, mic_pos, mic_axis, scene.TABLE_Z))
    return names, np.stack(windows)


def audio_ceiling(seeds: range | list[int], task: str = "phone", position_noise: float = 0.0,
                  **overrides: Any) -> dict[str, Any]:
    """Per rule: share of `seeds` whose first observation is nearest the ringing phone's expected window.

    Returns `{seeds, position_noise, rules: {rule: {right_share, right, margin_median}}, per_seed: [{seed,
    ringing, picks}]}`; `margin_median`: the median over seeds of (second-best distance - best) / best, how clear
    each choice is."""
    from ppsmm.envs import make_task

    env = make_task(task, **overrides)
    feats = {rule: _features(rule) for rule in RULES}
    right = {rule: 0 for rule in RULES}
    margins: dict[str, list[float]] = {rule: [] for rule in RULES}
    per_seed = []
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=int(seed))
            observed = obs["audio/mics"]
            ringing = f"phone{env.ringing}"
            # the same position errors for every rule; only the waveform rule compares noise-free windows
            rendered = {noisy: candidate_windows(env, noisy, position_noise, np.random.default_rng([int(seed), 7]))
                        for noisy in (False, True)}
            picks = {}
            for rule, feat in feats.items():
                names, windows = rendered[rule != "waveform"]
                target = feat(observed)
                dist = np.array([float(np.sum((feat(w) - target) ** 2)) for w in windows])
                order = np.argsort(dist)
                picks[rule] = names[int(order[0])]
                right[rule] += picks[rule] == ringing
                margins[rule].append(float((dist[order[1]] - dist[order[0]]) / max(dist[order[0]], 1e-20)))
            per_seed.append({"seed": int(seed), "ringing": ringing, "picks": picks})
    finally:
        env.close()
    n = len(per_seed)
    return {"task": task, "seeds": [r["seed"] for r in per_seed], "position_noise": position_noise,
            "rules": {rule: {"right_share": right[rule] / n if n else 0.0, "right": right[rule],
                             "margin_median": float(np.median(margins[rule])) if n else 0.0} for rule in RULES},
            "per_seed": per_seed}


def against_first_chunk(ceiling: dict[str, Any], first_chunk: dict[str, Any], rule: str = "levels"
                        ) -> dict[str, dict[str, Any]]:
    """Per first-chunk row (`ppsmm.diagnostics.first_chunk` result: `candidates`, `right`, `rows.<row>.per_seed`
    on the same seeds): its share of right first chunks on the seeds `rule` reads right and on those it misses.
    Equal shares say a policy's misses do not follow where the audio is hard to read with that position error."""
    names = first_chunk["candidates"]
    right = [names[i] for i in first_chunk["right"]]
    if [r["ringing"] for r in ceiling["per_seed"]] != right:
        raise ValueError("first_chunk: its seeds' ringing phones differ from the ceiling's; run both on the same "
                         f"seeds (ceiling: {ceiling['seeds'][:3]}..., {len(ceiling['seeds'])} seeds)")
    readable = [r["picks"][rule] == r["ringing"] for r in ceiling["per_seed"]]
    out = {}
    for row, entry in first_chunk["rows"].items():
        ok = [p == r for p, r in zip(entry["per_seed"], right)]
        split = {flag: [o for o, f in zip(ok, readable) if f is flag] for flag in (True, False)}
        out[row] = {"right": sum(ok), "readable_seeds": len(split[True]),
                    "right_share_where_readable": _share(split[True]),
                    "right_share_where_not": _share(split[False])}
    return out


def _share(flags: list[bool]) -> float | None:
    return sum(flags) / len(flags) if flags else None


def main(argv: list[str] | None = None) -> None:
    from ppsmm.checkpoint import write_json
    from ppsmm.overrides import parse_sets

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="phone", help="a task with audio/mics and phones (default: phone)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed-start", type=int, default=1000)
    p.add_argument("--position-noise-cm", type=float, default=0.0,
                   help="std of an error on each phone's x and y the decoder assumes (cm; default 0: exact)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets", help="task option")
    p.add_argument("--first-chunk", type=Path, default=None, metavar="JSON",
                   help="a first-chunk result or bench stage record on the same seeds: split its rows' right "
                        "first chunks by whether the `levels` rule reads the seed")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    result = audio_ceiling(range(args.seed_start, args.seed_start + args.episodes), args.task,
                           args.position_noise_cm / 100.0, **parse_sets(args.sets))
    from ppsmm.versioning import commit_at_start

    result["commit"] = commit_at_start()
    if args.first_chunk is not None:
        from ppsmm.checkpoint import read_json

        recorded = read_json(args.first_chunk)
        result["against_first_chunk"] = against_first_chunk(result, recorded.get("result", recorded))
    write_json(args.out, result)
    for rule, r in result["rules"].items():
        print(f"{rule:9s} {r['right']}/{len(result['seeds'])} seeds on the ringing phone "
              f"(median margin {r['margin_median']:.3g})")
    for row, r in result.get("against_first_chunk", {}).items():
        print(f"  first chunk of {row}: {r['right']} right; where `levels` reads the seed "
              f"{_pct(r['right_share_where_readable'])} of {r['readable_seeds']}, elsewhere "
              f"{_pct(r['right_share_where_not'])}")


def _pct(share: float | None) -> str:
    return "-" if share is None else f"{100 * share:.0f}%"


if __name__ == "__main__":
    main()
