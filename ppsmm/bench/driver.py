"""Running a bench: its plan's stages (`ppsmm.bench.plan`), here in plan order with each run's readers moved up to
follow its training (`ppsmm.bench.stage_graph.run_grouped`), leaving for later what another process sharing the
folder runs now (`ppsmm.bench.sharing`), or through an executor; the report is rewritten as they finish
(`ppsmm.bench.report`, at most once a minute, and at the end)."""
from __future__ import annotations

import time
import traceback
from pathlib import Path
from typing import Any, Callable

import torch

from ppsmm.bench.config import BenchConfig
from ppsmm.bench.plan import bench_plan
from ppsmm.bench.runner import Bench
from ppsmm.bench.sharing import shared_order
from ppsmm.bench.stage_graph import dependencies, run_grouped
from ppsmm.checkpoint import write_json
from ppsmm.versioning import commit_at_start

REPORT_EVERY_S = 60.0
"""The report is rewritten after a stage only when this long has passed since it last was (and always after a
failed stage and at the end). Drawing it is ~1 s per call (its figures); bench stages take minutes to hours, so a
real bench still sees it after every stage, while a rerun that finds its stages done, or a tiny bench, no longer
redraws it once per stage: measured on the tests' tiny bench, 30 rewrites were 27.8 of the 31 s of a rerun that
ran nothing."""


class ReportPacer:
    """Calls `write()` at most once per `every` seconds, unless forced."""

    def __init__(self, write: Callable[[], Any], every: float = REPORT_EVERY_S):
        self.write, self.every, self.last = write, every, time.monotonic()

    def __call__(self, force: bool = False) -> None:
        if force or time.monotonic() - self.last >= self.every:
            self.write()
            self.last = time.monotonic()


def run_bench(cfg: BenchConfig, out: Path, base_path: Path | None = None, command: str = "ppsmm bench",
              only: Callable[[list[str]], list[str]] | None = None, executor: Any = None,
              device: torch.device | str | None = None, log: str = "none", joined: bool = False,
              between_stages: Callable[[], Any] | None = None) -> dict:
    """Run (or continue) every stage, rewriting the report as they finish (`ReportPacer`); a failed stage is
    reported and retried on the next run while the others go on. Returns the summary. `only`: the plan's stage
    names to run, given all of them (None: every stage). `log` (`--log`, `ppsmm.curves`): where every trained
    stage's curves go besides its `losses.jsonl`; no key depends on it. `joined`: this run shares the folder
    with a whole run of the same configuration that started it (`ppsmm bench` run twice), so the record of
    that run (`bench.json`) is left as it is. `between_stages`: called after each stage run here (the command
    takes over the locks of a run it joined once that run has ended).

    `executor`: None runs the stages here, in plan order; otherwise an object with
    `run(bench, base_path, stage_names, after_each)` that runs them elsewhere and records failures in
    `bench.errors` (`ppsmm.bench.ray_executor.RayExecutor`)."""
    from ppsmm.bench.report import write_report

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bench = Bench(cfg, out, base_path, command, device, log)
    # a partial (`--only`) or joined run does not restart the record
    if (only is None and not joined) or not (out / "bench.json").exists():
        write_json(out / "bench.json", {"config": cfg.to_dict(), "command": command, "commit": commit_at_start(),
                                        "inference_precision": bench.precision,
                                        "base_sha256": bench.base_sha, "started": time.strftime("%Y-%m-%d %H:%M:%S")})
    plan = bench_plan(bench)
    chosen = None if only is None else set(only([n for n, _ in plan]))  # `--only` (`commands.bench._stage_filter`)
    stages = [(n, fn) for n, fn in plan if chosen is None or n in chosen]
    pace = ReportPacer(lambda: write_report(bench))
    if executor is not None:
        executor.run(bench, None if base_path is None else str(base_path), [n for n, _ in stages], pace)
        return write_report(bench)
    needs = dependencies([n for n, _ in plan])  # over the whole plan: an `--only eval/` stage waits on a training
    by_name = dict(stages)
    # each run's readers right after its training: a lost folder costs the runs under way (`run_grouped`)
    stages = [(n, by_name[n]) for n in run_grouped([n for n, _ in stages], needs)]
    for i, (name, fn) in enumerate(shared_order(stages, needs, bench.ledger.running)):
        print(f"[bench] stage {i + 1}/{len(stages)}: {name}", flush=True)
        try:
            fn()
            bench.errors.pop(name, None)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as err:  # noqa: BLE001 (one failed stage must not stop the benchmark)
            bench.errors[name] = f"{type(err).__name__}: {err}"
            print(f"[bench] stage {name} failed: {bench.errors[name]}\n{traceback.format_exc()}", flush=True)
        pace(force=name in bench.errors)
        if between_stages is not None:
            between_stages()
    return write_report(bench)

