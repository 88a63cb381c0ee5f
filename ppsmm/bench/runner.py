"""The bench's stages, in the order that makes a partial run most useful: data, the base, PPS, its ablation that
needs no training, the baselines and other ablations, the gamma sweep, velocity alignment, robustness. Every stage is
recorded in the ledger with a key over its inputs, so a rerun of the same command skips finished stages and a
killed one continues (training and evaluation also resume inside a stage). The report is rewritten after each."""
from __future__ import annotations

import dataclasses
import shutil
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from filelock import FileLock

from ppsmm.bases import LocalBase
from ppsmm.bench.config import SHARED_RUNS, TASK_PROXY, BenchConfig, stage_key
from ppsmm.bench.ledger import Ledger
from ppsmm.bench.measure import alignment, frame_sample, steered_path, tuned_fn
from ppsmm.checkpoint import read_json, write_json
from ppsmm.data import DemoData, load_dataset
from ppsmm.methods import RunContext, train_run
from ppsmm.methods.lora_mm import file_sha256, load_lora_mm
from ppsmm.policies import BaseAlone, ChunkPolicy, ProxyAlone
from ppsmm.policy_io import load_policy
from ppsmm.pps.latency import time_policies
from ppsmm.registry import METHODS
from ppsmm.versioning import git_commit

TUNED = "lora"  # the base fine-tuned on the demos without the new modality (alignment study)


class Bench:
    """One benchmark directory: `data/`, `runs/`, `evals/`, `stages/`, `figures/`, `REPORT.md`, `summary.json`."""

    def __init__(self, cfg: BenchConfig, out: Path, base_path: Path | None, command: str = "ppsmm bench"):
        self.cfg, self.out, self.command = cfg, Path(out), command
        self.base = LocalBase(base_path, bf16=True)
        self.base_sha = file_sha256(self.base.path / "model.safetensors")
        self.ledger = Ledger(self.out)
        self._data: dict[str, DemoData] = {}
        self.errors: dict[str, str] = {}

    # ----- keys: each stage's key covers everything its result depends on
    def data_key(self, task: str) -> str:
        return stage_key(task=task, demos=self.cfg.demos)

    def train_key(self, task: str, method: str) -> str:
        if method == "base":
            return stage_key(base=self.base_sha)
        method = SHARED_RUNS.get(method, method)
        return stage_key(data=self.data_key(task), method=method, train=self.cfg.train, proxy=self.cfg.proxy,
                         base=self.base_sha)

    def run_dir(self, task: str, method: str) -> Path:
        return self.out / "runs" / task / SHARED_RUNS.get(method, method)

    # ----- stages
    def data(self, task: str) -> dict:
        from ppsmm.commands.collect import collect

        path = self.out / "data" / task

        def work() -> dict:
            if not self._adoptable(path, task):
                collect(task, self.cfg.demos, path, seed=0, overwrite=path.exists(), command=self.command)
            data = load_dataset(path)
            return {"episodes": data.num_episodes, "frames": data.num_frames,
                    "expert_success_rate": data.meta.get("expert_success_rate"),
                    "attempted_seeds": len(data.meta.get("attempted_seeds", []))}

        return self.ledger.run(f"data/{task}", self.data_key(task), work)

    def _adoptable(self, path: Path, task: str) -> bool:
        """A dataset already at `path` (e.g. from `ppsmm collect` into the same layout) is used if it holds this
        task's successful demos from seed 0 in the requested number."""
        try:
            data = load_dataset(path)
        except (FileNotFoundError, ValueError, KeyError, OSError):
            return False
        meta = data.meta
        return (meta.get("task") == task and data.num_episodes == self.cfg.demos and meta.get("only_success", True)
                and not meta.get("task_overrides") and (meta.get("attempted_seeds") or [None])[0] == 0)

    def dataset(self, task: str) -> DemoData:
        if task not in self._data:
            self.data(task)
            self._data[task] = load_dataset(self.out / "data" / task)
        return self._data[task]

    def train(self, task: str, method: str) -> dict:
        method = SHARED_RUNS.get(method, method)
        run_dir, key = self.run_dir(task, method), self.train_key(task, method)

        def work() -> dict:
            data = self.dataset(task)
            self._adopt_or_clear(run_dir, task, method)
            ctx = RunContext(task=task, data=data, base=self.base, run_dir=run_dir, train=self.cfg.train,
                             proxy=self.cfg.proxy)
            train_run(method, ctx, {"instruction": data.instruction, "data": str(self.out / "data" / task),
                                    "base": str(self.base.path), "command": self.command, "commit": git_commit()})
            info = read_json(run_dir / "run.json")
            return {"train_seconds": info["train_seconds"], "parameters": trained_parameters(run_dir),
                    "commit": info.get("commit")}

        # Two bench processes may share a directory (one training, one evaluating): one trains a run at a time.
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(str(run_dir.parent / f".{method}.lock")):
            return self.ledger.run(f"train/{task}/{method}", key, work, on_stale=lambda: shutil.rmtree(run_dir, True))

    def _adopt_or_clear(self, run_dir: Path, task: str, method: str) -> None:
        """A run dir written outside this ledger (e.g. `ppsmm train` into the same layout) is resumed only if it
        was configured exactly as this bench would configure it."""
        info_path = run_dir / "run.json"
        if not info_path.exists():
            return
        info = read_json(info_path)
        same = (info.get("method") == method and info.get("task") == task
                and info.get("train") == dataclasses.asdict(self.cfg.train)
                and info.get("proxy") == self.cfg.proxy.to_dict()
                and Path(info.get("data", "")).resolve() == (self.out / "data" / task).resolve())
        if not same:
            print(f"[bench] {run_dir}: configured differently from this bench; retraining")
            shutil.rmtree(run_dir)

    def policy(self, task: str, method: str, gamma: float) -> ChunkPolicy:
        data = self.dataset(task)
        if method == "base":
            return BaseAlone(self.base, data.instruction)
        self.train(task, method)
        if method == TASK_PROXY:
            proxy = load_policy(self.run_dir(task, method) / "task" / "model")[0]
            return ProxyAlone(proxy, np.asarray(self.base.action_mean), np.asarray(self.base.action_std))
        return METHODS.get(method)().load(self.run_dir(task, method), self.base, data.instruction, gamma)

    def evaluate(self, task: str, method: str, gamma: float | None = None, perturb_at: int | None = None,
                 label: str | None = None) -> dict:
        from ppsmm.commands.eval import evaluate

        gamma = self.cfg.gamma if gamma is None else gamma
        label = label or method
        path = self.out / "evals" / task / f"{label}.json"
        key = stage_key(train=self.train_key(task, method), gamma=gamma, episodes=self.cfg.episodes,
                        seed_start=self.cfg.seed_start, perturb_at=perturb_at,
                        overrides=dict(self.cfg.task_overrides))

        def clear() -> None:
            path.unlink(missing_ok=True)
            path.with_suffix(".jsonl").unlink(missing_ok=True)

        def work() -> dict:
            result = evaluate(task, self.policy(task, method, gamma), method, self.cfg.episodes,
                              self.cfg.seed_start, path, gamma, self.cfg.num_envs, dict(self.cfg.task_overrides),
                              perturb_at)
            return {k: result[k] for k in ("task", "method", "gamma", "episodes", "successes", "success_rate",
                                           "ci95", "perturb_at", "seed_start", "commit", "outcomes")} | {"file": path.name}

        return self.ledger.run(f"eval/{task}/{label}", key, work, on_stale=clear)

    def latency(self, task: str, method: str) -> dict:
        key = stage_key(train=self.train_key(task, method), batches=self.cfg.latency_batches,
                        chunks=self.cfg.latency_chunks)

        def work() -> dict:
            data = self.dataset(task)
            policies = {"base": BaseAlone(self.base, data.instruction)}
            if method != "base":
                policies[method] = self.policy(task, method, self.cfg.gamma)
            result = time_policies(policies, data, self.cfg.latency_batches, self.cfg.latency_chunks)
            result["threads"] = torch.get_num_threads()
            return result

        return self.ledger.run(f"latency/{task}/{method}", key, work)

    def perturb_step(self, task: str) -> int:
        data = self.dataset(task)
        return max(1, int(round(self.cfg.perturb_fraction * data.num_frames / data.num_episodes)))

    def robustness(self, task: str, method: str) -> dict:
        return self.evaluate(task, method, perturb_at=self.perturb_step(task), label=f"{method}-perturbed")

    def alignment(self, task: str, tuned: bool = False) -> dict:
        """Velocity alignment along PPS's steered denoising paths (and the steering figure). `tuned=True` adds
        the LoRA-tuned base's velocity (tuned-base) as a separate stage, so the PPS-only part need not wait for
        that extra training."""
        from ppsmm.report.steering import steering_figure

        parts = {"pps": self.train_key(task, "pps"), "gamma": self.cfg.gamma, "frames": self.cfg.alignment_frames,
                 "shown": self.cfg.steering_frames, "version": 2}
        if tuned:
            parts["tuned"] = self.train_key(task, TUNED)
        figure = self.out / "figures" / f"steering-{task}.png"

        def work() -> dict:
            data = self.dataset(task)
            run = self.run_dir(task, "pps")
            self.train(task, "pps")
            task_proxy = load_policy(run / "task" / "model")[0].eval()
            reference = load_policy(run / "reference" / "model")[0].eval()
            idx = frame_sample(data, self.cfg.alignment_frames)
            obs = data.observation(idx)
            extra = {}
            if tuned:
                self.train(task, TUNED)
                model = load_lora_mm(self.run_dir(task, TUNED) / "lora_mm" / "model")[0].eval()
                extra["tuned"] = tuned_fn(model, obs, data.instruction)
            with torch.no_grad():
                path = steered_path(self.base, data.instruction, task_proxy, reference, obs, self.cfg.gamma,
                                    extra=extra)
            result = {"frames": idx.tolist(), "gamma": self.cfg.gamma, "cosine": alignment(path)}
            if not tuned:
                shown = np.arange(min(self.cfg.steering_frames, len(idx)))
                steering_figure(path, shown, self.base, f"{task}: steered denoising (gamma {self.cfg.gamma})", figure)
                result["figure"] = str(figure.relative_to(self.out))
            return result

        return self.ledger.run(f"alignment/{task}" + ("/tuned" if tuned else ""), stage_key(**parts), work)

    # ----- the plan
    def plan(self) -> list[tuple[str, Callable[[], Any]]]:
        """Stages in the order that makes a partial run most useful: what needs no baseline training (the base,
        PPS, its reference-free ablation, the gamma sweep, their robustness) comes before the baselines."""
        cfg, tasks = self.cfg, self.cfg.tasks
        stages: list[tuple[str, Callable[[], Any]]] = []
        add = lambda name, fn: stages.append((name, fn))  # noqa: E731

        def method_stages(m: str) -> None:
            for t in tasks:
                if m not in SHARED_RUNS and m != "base":
                    add(f"train/{t}/{m}", lambda t=t, m=m: self.train(t, m))
                if m in cfg.methods:
                    add(f"eval/{t}/{m}", lambda t=t, m=m: self.evaluate(t, m))
                    if m != "base":
                        add(f"latency/{t}/{m}", lambda t=t, m=m: self.latency(t, m))

        def robustness_stages(methods: list[str]) -> None:
            for t in tasks:
                for m in methods:
                    add(f"eval/{t}/{m}-perturbed", lambda t=t, m=m: self.robustness(t, m))

        for t in tasks:
            add(f"data/{t}", lambda t=t: self.data(t))
        first = [m for m in ("base", "pps", "pps-no-ref") if m in cfg.methods or m in cfg.robustness]
        for m in first:
            method_stages(m)
        if "pps" in cfg.methods:
            for t in tasks:
                for g in cfg.gammas:
                    if g not in (0.0, cfg.gamma):  # 0 is the base bit for bit; cfg.gamma is the main row
                        add(f"eval/{t}/pps-g{g:g}", lambda t=t, g=g: self.evaluate(t, "pps", g, label=f"pps-g{g:g}"))
            for t in tasks:
                add(f"eval/{t}/{TASK_PROXY}", lambda t=t: self.evaluate(t, TASK_PROXY))
            for t in tasks:
                add(f"alignment/{t}", lambda t=t: self.alignment(t))
        robustness_stages([m for m in cfg.robustness if m in first])
        rest = [m for m in cfg.methods_to_train() if m not in first]
        for m in rest[:2]:  # the two strongest baselines in the paper (Specialist, LoRA-MM) before the analysis
            method_stages(m)
        if "pps" in cfg.methods:
            for t in tasks:
                add(f"train/{t}/{TUNED}", lambda t=t: self.train(t, TUNED))
                add(f"alignment/{t}/tuned", lambda t=t: self.alignment(t, tuned=True))
        for m in rest[2:]:
            method_stages(m)
        robustness_stages([m for m in cfg.robustness if m not in first])
        return stages


def run_bench(cfg: BenchConfig, out: Path, base_path: Path | None = None, command: str = "ppsmm bench",
              only: Callable[[str], bool] | None = None) -> dict:
    """Run (or continue) every stage, rewriting the report after each; a failed stage is reported and retried on
    the next run while the others go on. Returns the summary."""
    from ppsmm.bench.report import write_report

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bench = Bench(cfg, out, base_path, command)
    if only is None or not (out / "bench.json").exists():  # a partial (`--only`) run does not restart the record
        write_json(out / "bench.json", {"config": cfg.to_dict(), "command": command, "commit": git_commit(),
                                        "base_sha256": bench.base_sha, "started": time.strftime("%Y-%m-%d %H:%M:%S")})
    stages = [(n, fn) for n, fn in bench.plan() if only is None or only(n)]
    for i, (name, fn) in enumerate(stages):
        print(f"[bench] stage {i + 1}/{len(stages)}: {name}", flush=True)
        try:
            fn()
            bench.errors.pop(name, None)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as err:  # noqa: BLE001 (one failed stage must not stop the benchmark)
            bench.errors[name] = f"{type(err).__name__}: {err}"
            print(f"[bench] stage {name} failed: {bench.errors[name]}\n{traceback.format_exc()}", flush=True)
        write_report(bench)
    return write_report(bench)


def trained_parameters(run_dir: Path) -> dict[str, int]:
    """Trainable parameters of each trained stage of a run (`stage -> count`)."""
    counts = {}
    for config in sorted(Path(run_dir).glob("*/model/config.json")):
        stage, info = config.parent.parent.name, read_json(config)
        if "trainable" in info:  # LoRA-MM / LoRA: adapters + new encoder
            counts[stage] = int(info["trainable"]["total"])
        elif (config.parent / "model.safetensors").exists():
            counts[stage] = load_policy(config.parent)[0].trainable_parameters()
        else:  # DSRL: every tensor of its networks
            from safetensors import safe_open

            with safe_open(str(next(config.parent.glob("*.safetensors"))), "pt") as f:
                counts[stage] = int(sum(int(np.prod(f.get_slice(k).get_shape())) for k in f.keys()))
    return counts
