"""The bench: one directory of stages (data, training, evaluations, studies), each recorded in the ledger with a
key over its inputs, so a rerun of the same command skips finished stages and a killed one continues (training and
evaluation also resume inside a stage); the report is rewritten as they finish. `Bench` holds the keys, the data, the
training and the evaluations; its studies are in `ppsmm.bench.studies`, the order of its stages in
`ppsmm.bench.plan`, running them in `ppsmm.bench.driver`."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Callable

import torch
from filelock import FileLock

from ppsmm.augment import DEFAULT_AUGMENTATION
from ppsmm.backbones import backbone_files
from ppsmm.bases import make_base
from ppsmm.bench.config import (HELD_OUT_SEED, REBUILT_SUFFIX, BenchConfig, budget_label, diagnostic_owner,
                                needs_training, run_owner, stage_key)
from ppsmm.bench.ledger import Ledger
from ppsmm.bench.lineage import evaluated_weights
from ppsmm.bench.machines import replay_machine_note
from ppsmm.checkpoint import read_json
from ppsmm.data import DemoData, load_dataset
from ppsmm.dataset_files import SIDECAR
from ppsmm.methods import RunContext, load_method_policy, run_record, train_run
from ppsmm.methods.common import LoadOptions, stage_budgets
from ppsmm.policies import ChunkPolicy, base_device
from ppsmm.precision import precision_name
from ppsmm.provenance import KeyMismatch, data_fingerprint, weights_fingerprint
from ppsmm.registry import METHODS
from ppsmm.curves import check_log
from ppsmm.training import TrainConfig
from ppsmm.versioning import commit_at_start

if TYPE_CHECKING:
    from ppsmm.lerobot_policy import LerobotPolicy


class Bench:
    """One benchmark directory: `data/`, `runs/`, `evals/`, `stages/`, `figures/`, `REPORT.md`, `summary.json`."""

    def __init__(self, cfg: BenchConfig, out: Path, base_path: Path | None, command: str = "ppsmm bench",
                 device: torch.device | str | None = None, log: str = "none"):
        self.cfg, self.out, self.command = cfg, Path(out), command
        # Where the trained stages' curves go (`--log`, `ppsmm.curves`): outside the config, as `device` is,
        # so that no stage key, run key or evaluation key depends on it.
        self.log = check_log(log)
        # A movable base is placed on `device`; every stage's networks then run there too.
        self.base = make_base(base_path, cfg.precision, device or "cpu", allow_sighted_base=cfg.allow_sighted_base)
        self.base_sha = self.base.fingerprint()
        # What inference runs in (`cfg.precision`, resolved): part of every measured stage's key, so a bench
        # continued with another precision reruns its evaluations instead of mixing them.
        self.precision = precision_name(enabled=self.base.bf16)
        self.ledger = Ledger(self.out)
        self._data: dict[str, DemoData] = {}
        self.errors: dict[str, str] = {}

    # ----- keys: each stage's key covers everything its result depends on
    def data_key(self, task: str) -> str:
        return stage_key(task=task, demos=self.cfg.demos)

    def train_key(self, task: str, method: str) -> str:
        if not needs_training(method):
            return stage_key(base=self.base_sha)
        method = run_owner(method)
        # The augmentation enters the key only when it is not the default, so the keys of runs trained before the
        # bench could change it stay valid.
        augment = {} if self.cfg.augment == DEFAULT_AUGMENTATION else {"augment": self.cfg.augment}
        own = self.cfg.method_configs.get(method)  # a method's own config, keyed only where it is not the default
        files = backbone_files(self.cfg.proxy.encoder_kwargs or {})  # a backbone file's bytes, only where one is named
        return stage_key(data=self.data_key(task), method=method, train=self.cfg.run_train(method),
                         proxy=self.cfg.proxy, base=self.base_sha, **augment,
                         **({"method_config": own} if own is not None else {}),
                         **({"backbone_files": files} if files else {}))

    def run_dir(self, task: str, method: str) -> Path:
        return self.out / "runs" / task / run_owner(method)

    # ----- stages
    def data(self, task: str) -> dict:
        path, name, key = self.out / "data" / task, f"data/{task}", self.data_key(task)
        recorded = self.ledger.get(name, key)

        def work() -> dict:
            data = self._collected(path, task, self.cfg.demos, seed=0)
            counts = {"episodes": data.num_episodes, "frames": data.num_frames,
                      "expert_success_rate": data.meta.get("expert_success_rate"),
                      "attempted_seeds": len(data.meta.get("attempted_seeds", []))}
            result = {**counts, "fingerprint": data_fingerprint(data, made_by=False)}  # what the episodes hold
            if recorded is not None and counts != {k: recorded.get(k) for k in counts}:  # other episodes
                raise RuntimeError(f"{name}: the dataset collected again differs from the recorded one (recorded "
                                   f"{recorded}, collected {counts}); the stages recorded on it cannot be resumed")
            if recorded is not None and recorded.get("fingerprint") is not None:
                # The same episodes, but another machine may render or simulate them a few ulps apart: runs
                # trained on either are keyed on their own data (`run.json`), so they never resume on the other.
                result["same_as_recorded"] = recorded["fingerprint"] == result["fingerprint"]
                print(f"[bench] {name}: collected again; its content is "
                      f"{'identical to' if result['same_as_recorded'] else 'not bit-identical to'} the recorded one")
            return result

        return self.ledger.run(name, key, work, outputs_present=lambda: (path / SIDECAR).is_file())

    def _collected(self, path: Path, task: str, episodes: int, seed: int) -> DemoData:
        """The dataset at `path` if it holds `episodes` successful expert episodes of `task` on its defaults from
        seed `seed` (e.g. written by `ppsmm collect` into the same layout), else one collected there now."""
        from ppsmm.collection import collect

        try:
            data = load_dataset(path)
            meta = data.meta
            if (meta.get("task") == task and data.num_episodes == episodes and meta.get("only_success", True)
                    and not meta.get("task_overrides") and (meta.get("attempted_seeds") or [None])[0] == seed):
                return data
        except (FileNotFoundError, ValueError, KeyError, OSError):
            pass
        collect(task, episodes, path, seed=seed, overwrite=path.exists(), command=self.command)
        return load_dataset(path)

    def held_out(self, task: str) -> DemoData:
        """`cfg.held_out_demos` successful expert episodes from seed `HELD_OUT_SEED` (frames no method trains on,
        for the alignment study), collected once into `data/<task>-held-out`; a lock keeps two stages of a
        parallel executor from collecting them at once."""
        path = self.out / "data" / f"{task}-held-out"
        with FileLock(str(path) + ".lock"):
            return self._collected(path, task, self.cfg.held_out_demos, seed=HELD_OUT_SEED)

    def dataset(self, task: str) -> DemoData:
        if task not in self._data:
            self.data(task)
            self._data[task] = load_dataset(self.out / "data" / task)
        return self._data[task]

    def train(self, task: str, method: str, need_run: bool = True) -> dict:
        """`method`'s training on `task` (recorded: not repeated under the same key). `need_run`: the caller reads
        the run, so a recorded training whose run is gone (a new machine) is trained again under its key; False
        (the plan's own training stage) takes the record as done, and the run is rebuilt only when a stage that
        reads it runs (`ppsmm.bench.stage_graph.run_grouped` puts those right after it)."""
        method = run_owner(method)
        run_dir, key = self.run_dir(task, method), self.train_key(task, method)
        recorded = self.ledger.get(f"train/{task}/{method}", key)
        earlier = self.ledger.record(f"train/{task}/{method}") if recorded is not None else None  # being replaced

        def work() -> dict:
            self.train_into(task, method, run_dir, self.cfg.run_train(method))
            info = read_json(run_dir / "run.json")
            parameters = METHODS.get(method)().trainable_parameters(run_dir)
            weights = weights_fingerprint(run_dir)
            made_it = evaluated_weights(earlier)
            if made_it not in (None, weights):
                print(f"[bench] train/{task}/{method}: the rebuilt weights differ from those that made the recorded "
                      f"evaluation ({weights[:12]} vs {made_it[:12]}): the stages recorded before ran the earlier "
                      "weights")
            result = {"train_seconds": info["train_seconds"], "parameters": parameters,
                      "commit": info.get("commit"), "stages": stage_budgets(run_dir), "weights": weights,
                      "adopted_stages": {s: Path(d).name for s, d in info.get("adopted_stages", {}).items()}}
            if recorded is not None and made_it != weights:  # not shown to be the weights that made the evaluation
                result["replayed"] = self._replay(task, method)
            return result

        # Two bench processes may share a directory (one training, one evaluating): one trains a run at a time.
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(str(run_dir.parent / f".{method}.lock")):
            return self.ledger.run(f"train/{task}/{method}", key, work, on_stale=lambda: self._set_aside(run_dir),
                                   outputs_present=(lambda: run_record.is_done(run_dir)) if need_run else None)

    def _replay(self, task: str, method: str) -> dict | None:
        """`method`'s recorded main evaluation run again, on its seeds, with the rebuilt run (kept in
        `evals/<task>/<method>-rebuilt.json`): identical success, step count and outcome on every episode says the
        recorded evaluations came from the same weights (a different network rarely ends every episode on the same
        step); otherwise the two results, paired seed by seed, are the spread of one retraining under the same key.
        None if no evaluation is recorded."""
        from ppsmm.evaluation import evaluate, identical_to, paired_comparison

        evaluation = self.out / "evals" / task / f"{method}.json"
        if method not in self.cfg.methods or not evaluation.is_file():
            return None
        recording = read_json(evaluation)
        rows = recording["per_episode"]
        episodes = len(rows)
        policy = load_method_policy(METHODS.get(method)(), self.run_dir(task, method), self.base,
                                    self.dataset(task).instruction, self.cfg.gamma)
        replay = evaluate(task, policy, method, episodes, min(r["seed"] for r in rows),
                          self.out / "evals" / task / f"{method}{REBUILT_SUFFIX}.json", self.cfg.gamma,
                          self.cfg.num_envs, dict(self.cfg.task_overrides), restart=True)
        same = identical_to(replay["per_episode"], rows)
        print(f"[bench] train/{task}/{method}: the rebuilt run replays {same} of {episodes} recorded episodes "
              f"of eval/{task}/{method} exactly (success, steps, outcome); {replay['successes']} successes against "
              f"the recorded {sum(bool(r['success']) for r in rows)}")
        return {"evaluation": f"eval/{task}/{method}", "episodes": episodes, "identical": same,
                "machine": replay_machine_note(recording.get("machine"), replay["machine"]),
                "rebuilt": {k: replay[k] for k in ("success_rate", "ci95", "successes", "outcomes")},
                "paired": paired_comparison(rows, replay["per_episode"])}

    @staticmethod
    def _set_aside(run_dir: Path) -> None:
        """A finished run whose stage key changed (another budget, proxy, data or base): kept beside, not deleted."""
        if run_dir.exists():
            print(f"[bench] {run_dir}: its stage changed; moved to {run_record.set_aside(run_dir).name}")

    def train_into(self, task: str, method: str, run_dir: Path, train: TrainConfig) -> None:
        """Train (or resume) `method` on the bench's data into `run_dir` with `train`; proxies train where the
        base runs."""
        data = self.dataset(task)
        ctx = RunContext(task=task, data=data, base=self.base, run_dir=run_dir, train=train, proxy=self.cfg.proxy,
                         augment=self.cfg.augment,
                         device=base_device(self.base), log=self.log)
        self._adopt_or_set_aside(ctx, method)
        # A stage another of the bench's runs trains identically (PPS's reference for pps-no-tune) is copied from
        # it when that run has finished it under the same key (`run_record.adoptable`), not trained twice; a donor
        # the bench trains anyway is trained (or rebuilt) first.
        donors = {owner: self.run_dir(task, owner) for owner in METHODS.get(method).adopts_stages.values()}
        for owner in donors:
            if owner != method and owner in self.cfg.methods_to_train():
                self.train(task, owner)
        train_run(method, ctx, {"instruction": data.instruction, "data": str(self.out / "data" / task),
                                "base": self.base.source, "command": self.command, "commit": commit_at_start()},
                  donors=donors, method=METHODS.get(method)(self.cfg.method_config(method)))

    def _adopt_or_set_aside(self, ctx: RunContext, method: str) -> None:
        """An unfinished run in the bench's place (a killed stage, or `ppsmm train` into the same layout) is
        resumed when its recorded key is this bench's (`ppsmm.methods.run_record.key_differences`: a config field added at
        its unkeyed default is no difference); another configuration's run is moved aside, never deleted."""
        diff = run_record.key_differences(ctx.run_dir, run_record.train_key(method, ctx, self.cfg.method_config(method)))
        if diff:
            moved = run_record.set_aside(ctx.run_dir)
            print(f"[bench] {ctx.run_dir}: configured differently ({'; '.join(diff)}); moved to {moved.name}, "
                  "retraining")

    def policy(self, task: str, method: str, gamma: float, checkpoint: int | None = None) -> ChunkPolicy:
        """`method`'s (or a diagnostic's) policy; with `checkpoint`, as it was at that training step (its run's
        snapshot, loaded through the method: the bench never reads a run's layout)."""
        data = self.dataset(task)
        if needs_training(method):
            self.train(task, method)
        run = self.run_dir(task, method)
        if diagnostic_owner(method) is not None and method not in METHODS:
            owner = METHODS.get(run_owner(method))()
            options = LoadOptions(gamma, checkpoint=checkpoint).check_for(owner)
            return owner.load_diagnostic(method, run, self.base, data.instruction, options)
        return load_method_policy(METHODS.get(method)(), run, self.base, data.instruction, gamma, checkpoint,
                                  steering_schedule=self.schedule_of(method))

    def schedule_of(self, method: str) -> str:
        """The steering schedule `method`'s rows run with: the bench's for a steering method, else constant (the
        base, a diagnostic such as the task proxy alone, a study's row such as the privileged upper bound)."""
        steers = method in METHODS and METHODS.get(method).uses_steering_strength  # a study's row is not a method
        return self.cfg.steering_schedule if steers else "constant"

    def evaluate(self, task: str, method: str, gamma: float | None = None, perturb_at: int | None = None,
                 label: str | None = None, checkpoint: int | None = None, kind: str = "eval",
                 seeds: tuple[int, int] | None = None, extra: dict | None = None) -> dict:
        """`method` at `gamma` (the bench's by default), from its snapshot `checkpoint` if given, as the stage
        `<kind>/<task>/<label>` on `seeds` = (first seed, episodes) (the evaluation seeds by default); `extra`
        is recorded with the result (and keyed)."""
        gamma = self.cfg.gamma if gamma is None else gamma
        label = label or method
        parts = {} if checkpoint is None else {"checkpoint": checkpoint}
        make_policy = lambda: self.policy(task, method, gamma, checkpoint)  # noqa: E731
        return self.episode_stage(f"{kind}/{task}/{label}", task, method, make_policy, gamma,
                                  dict(train=self.train_key(task, method), **parts, **(extra or {})), perturb_at,
                                  checkpoint, seeds, extra)

    def episode_stage(self, stage: str, task: str, method: str, make_policy: Callable[[], ChunkPolicy],
                      gamma: float, parts: dict, perturb_at: int | None = None,
                      checkpoint: int | None = None, seeds: tuple[int, int] | None = None,
                      extra: dict | None = None, external: Callable[["LerobotPolicy"], dict] | None = None) -> dict:
        """The closed-loop evaluation stage `stage` (`<kind>/<task>/<label>`) of the policy `make_policy()` builds:
        `cfg.episodes` episodes from `cfg.seed_start` (or `seeds` = (first seed, episodes)), resumable in
        `evals/<task>/<label>.jsonl` (a validation stage's in `evals/<task>/validate/`). `external`: for a checkpoint
        from outside the bench (`ppsmm.lerobot_policy.LerobotPolicy`), what the stage records of it
        (`external(policy)`); its fingerprint then keys the episodes and its `record()` goes into the evaluation
        JSON, as `ppsmm eval --policy` writes them."""
        from ppsmm.evaluation import evaluate

        kind, _, label = stage.split("/", 2)
        folder = self.out / "evals" / task / ("validate" if kind == "validate" else "")
        path = folder / f"{label}.json"
        seed_start, episodes = seeds or (self.cfg.seed_start, self.cfg.episodes)
        schedule = self.schedule_of(method)  # keyed only when not the paper's constant: earlier keys hold
        key = stage_key(**parts, gamma=gamma, episodes=episodes, seed_start=seed_start,
                        perturb_at=perturb_at, overrides=dict(self.cfg.task_overrides), precision=self.precision,
                        **({} if schedule == "constant" else {"steering_schedule": schedule}))

        def clear() -> None:  # an evaluation of another key: kept beside (`.superseded-<time>`), never deleted
            for done in (path, path.with_suffix(".jsonl")):
                if done.exists():
                    run_record.set_aside(done)

        def work() -> dict:
            policy = make_policy()
            own = {} if external is None else {"run_fingerprint": policy.fingerprint, "record": policy.record()}
            run = lambda: evaluate(task, policy, method, episodes, seed_start, path, gamma,
                                   self.cfg.num_envs, dict(self.cfg.task_overrides), perturb_at,
                                   steering_schedule=schedule, **own)
            try:
                result = run()
            except KeyMismatch as err:  # this stage never finished: its partial episodes are another key's
                print(f"[bench] {stage}: set aside its unfinished evaluation and starting over ({err})")
                clear()
                result = run()
            return {k: result[k] for k in ("task", "method", "gamma", "episodes", "successes", "success_rate",
                                           "ci95", "perturb_at", "seed_start", "commit", "outcomes", "machine")} | {
                "file": str(path.relative_to(self.out / "evals" / task)), "checkpoint": checkpoint, **(extra or {})} | (
                {} if external is None else {"external": external(policy)})

        return self.ledger.run(stage, key, work, on_stale=clear)

    def budget(self, task: str, label: str, step: int) -> dict:
        """`label` evaluated at training step `step` (the budget axis); the last step is the final model, i.e. the
        main evaluation `eval/<task>/<label>`."""
        if step >= self.cfg.train.steps:
            return self.evaluate(task, label)
        return self.evaluate(task, label, label=budget_label(label, step), checkpoint=step)

    def perturb_step(self, task: str) -> int:
        data = self.dataset(task)
        return max(1, int(round(self.cfg.perturb_fraction * data.num_frames / data.num_episodes)))

    def robustness(self, task: str, method: str) -> dict:
        return self.evaluate(task, method, perturb_at=self.perturb_step(task), label=f"{method}-perturbed")
