"""Bench stages as Ray tasks (`ppsmm bench ... --executor ray [--address ADDR]`).

Each planned stage is one task asking for 1 CPU (and 1 GPU when the bench runs on cuda) and taking the object refs
of the stages it needs (`ppsmm.bench.stage_graph`), so Ray starts it only after they finished. A worker rebuilds
the `Bench` from its configuration and runs the stage through the same code as the in-process executor: the
ledger stays the source of truth (a finished stage returns its record at once), and training and evaluation
resume inside a stage, so a retried task continues where a killed one stopped. A task that fails or whose worker
dies is retried `retries` times, then reported as the stage's error; the stages that need it are reported as not
run. The driver rewrites the report after every finished task. Workers must see the bench directory at the same
path (one machine, or a shared filesystem) and have ppsmm installed.

Ray is imported here only, when this executor runs: the core and the in-process bench never import it.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from ppsmm.bench.stage_graph import dependencies, dependency_order

# Passed to every worker: the thread settings a 2-core machine needs (docs/design.md section 2), offline hubs, the base.
WORKER_ENV = ("OPENBLAS_NUM_THREADS", "MUJOCO_GL", "HF_HUB_OFFLINE", "PPSMM_BASE", "PYTHONPATH")
_BENCHES: dict[str, Any] = {}  # per worker process: Bench objects by their spec, so a reused worker loads once


@dataclass(frozen=True)
class RayExecutor:
    """Attributes:
        address: a running cluster to join (`ray start --head` prints it; "auto" finds a local one); None starts
            a local instance for this bench (or uses the one this process already started).
        retries: how often a failed or killed stage task is run again before it is reported.
        gpus_per_stage: 1 when the bench runs on cuda, else 0.
        plugins: `--plugin` modules every worker imports before it builds the bench.
        cpus_per_stage: CPUs each stage task reserves, and the torch threads it runs with. Results equal the
            in-process bench's run with as many threads (float reductions depend on the thread count).
        num_cpus: CPUs of a local instance started here (None: all of the machine's).
        device: where each worker runs the base (`--device`, resolved).
    """

    address: str | None = None
    retries: int = 2
    gpus_per_stage: float = 0
    cpus_per_stage: int = 1
    plugins: tuple[str, ...] = ()
    num_cpus: int | None = None
    device: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) or self.retries < 0:
            raise ValueError(f"--retries: expected an integer >= 0, got {self.retries!r}")
        if isinstance(self.cpus_per_stage, bool) or not isinstance(self.cpus_per_stage, int) or self.cpus_per_stage < 1:
            raise ValueError(f"--stage-cpus: expected an integer >= 1, got {self.cpus_per_stage!r}")

    def run(self, bench: Any, base: str | None, stages: Sequence[str], after_each: Callable[[], Any]) -> None:
        """Run `stages` (plan order) of `bench` on the cluster; failures go to `bench.errors` by stage name."""
        ray = _import_ray()
        started = self._connect(ray)
        try:
            self._submit_and_wait(ray, bench, base, list(stages), after_each)
        finally:
            if started:
                ray.shutdown()

    def _connect(self, ray: Any) -> bool:
        """True when this call started (and must stop) the Ray instance."""
        if ray.is_initialized():
            return False
        env = {k: os.environ[k] for k in WORKER_ENV if k in os.environ}
        local = {"num_cpus": self.num_cpus, "include_dashboard": False} if self.address is None else {}
        ray.init(address=self.address, runtime_env={"env_vars": env}, **local)
        return True

    def _submit_and_wait(self, ray: Any, bench: Any, base: str | None, stages: list[str],
                         after_each: Callable[[], Any]) -> None:
        spec = {"config": bench.cfg, "out": str(Path(bench.out).resolve()), "base": _absolute(base),
                "command": bench.command, "plugins": list(self.plugins), "device": self.device, "log": bench.log,
                "threads": self.cpus_per_stage}
        task = ray.remote(_run_stage)
        needs, refs = dependencies(stages), {}
        resources = {"num_cpus": self.cpus_per_stage, "num_gpus": self.gpus_per_stage}
        for name in dependency_order(stages, needs):  # each after the stages it needs (object refs)
            refs[name] = task.options(name=f"ppsmm-bench:{name}", max_retries=self.retries, retry_exceptions=True,
                                      **resources).remote(spec, name, *[refs[n] for n in needs[name]])
        waiting = {ref: name for name, ref in refs.items()}
        while waiting:
            done, _ = ray.wait(list(waiting), num_returns=1)
            for ref in done:
                name = waiting.pop(ref)
                try:
                    ray.get(ref)
                    bench.errors.pop(name, None)
                    print(f"[bench] finished {name} ({len(refs) - len(waiting)}/{len(refs)})", flush=True)
                except ray.exceptions.RayError as err:
                    bench.errors[name] = _failure(name, err, needs[name], bench.errors, self.retries)
                    print(f"[bench] stage {name} failed: {bench.errors[name]}", flush=True)
                after_each()


def _failure(name: str, err: Exception, needs: list[str], errors: dict[str, str], retries: int) -> str:
    failed = [n for n in needs if n in errors]
    if failed:
        return f"not run: needs {', '.join(failed)}, which failed"
    cause = getattr(err, "cause", None) or err
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[-1] if text else ''} (after {retries} retries)"


def _absolute(base: str | None) -> str | None:
    """A base folder as an absolute path (workers may start elsewhere); a URL as it is."""
    if base is None or "://" in str(base) or ":" in str(base) and not Path(str(base)).exists():
        return base
    return str(Path(base).resolve())


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise ImportError("--executor ray: expected the optional dependency ray (pip install 'ppsmm[ray]'), "
                          f"got {err}") from err
    return ray


def _run_stage(spec: dict, name: str, *upstream: Any) -> Any:
    """One stage in a Ray worker (the `upstream` results only order it after the stages it needs)."""
    import torch

    from ppsmm.bench.plan import bench_plan
    from ppsmm.bench.runner import Bench

    torch.set_num_threads(spec["threads"])  # the CPUs this task reserved
    bench = _bench(spec, Bench)
    stages = dict(bench_plan(bench))
    if name not in stages:
        raise KeyError(f"stage {name!r}: expected one of the bench's planned stages, got none of that name")
    print(f"[bench] stage {name} (pid {os.getpid()})", flush=True)
    return stages[name]()


def _bench(spec: dict, bench_class: type) -> Any:
    from ppsmm.plugins import load_builtins, load_entry_points, load_plugins

    key = json.dumps({"config": spec["config"].to_dict(), **{k: v for k, v in spec.items() if k != "config"}},
                     sort_keys=True, default=str)
    if key not in _BENCHES:
        load_builtins()
        load_entry_points()
        load_plugins(spec["plugins"])
        # Ray made the stage's GPU the visible one; a movable base is placed there.
        bench = bench_class(spec["config"], Path(spec["out"]), spec["base"], spec["command"], spec["device"],
                            spec["log"])
        _BENCHES[key] = bench
    return _BENCHES[key]
