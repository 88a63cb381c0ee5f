"""`ppsmm study NAME ...`: every diagnostic, micro-benchmark and figure script behind one command line.

A study is registered in `STUDIES` by name with the module whose `main(argv)` runs it, a one-line summary, and the
method it studies (None: the framework, a base or a task). `ppsmm studies` lists them; `ppsmm study NAME --help`
shows a study's own flags. The modules import only when their study runs, so listing them needs torch alone.
"""
from __future__ import annotations

import importlib
import sys
from dataclasses import dataclass

from ppsmm.registry import STUDIES


@dataclass(frozen=True)
class Study:
    """A registered study: `module` (its `main(argv: list[str] | None)`), `summary`, and `studies` (the method
    it is about, or None)."""

    module: str
    summary: str
    studies: str | None = None

    def describe(self) -> str:
        """The line `ppsmm studies` prints after the name."""
        return self.summary + (f" [{self.studies}]" if self.studies else "")

    def run(self, name: str, argv: list[str]) -> int:
        """Run the study with `argv`; its usage line reads `ppsmm study NAME`."""
        main = importlib.import_module(self.module).main
        program, sys.argv[0] = sys.argv[0], f"ppsmm study {name}"
        try:
            return int(main(argv) or 0)
        finally:
            sys.argv[0] = program


_BUILTIN = {
    "alignment": Study("ppsmm.diagnostics.alignment", "velocity cosines of a PPS run's proxies and the base on "
                       "held-out frames", "pps"),
    "auxiliary": Study("ppsmm.diagnostics.auxiliary", "stage 2 with an auxiliary position target (Phone)", "pps"),
    "first-chunk": Study("ppsmm.diagnostics.first_chunk", "where each policy's first clean chunk heads, open loop",
                         "pps"),
    "grasps": Study("ppsmm.diagnostics.grasps", "how a policy's failed episodes went, grasp by grasp"),
    "privileged": Study("ppsmm.diagnostics.privileged", "PPS steered by a task proxy that knows the answer: the "
                        "upper bound of steering", "pps"),
    "probe": Study("ppsmm.diagnostics.probe", "a probe of a proxy's tokens for where the ringing phone is"),
    "marble-probe": Study("ppsmm.diagnostics.marble_probe", "a probe of a network's point-cloud tokens for where "
                          "Marble's marbles are"),
    "sensitivity": Study("ppsmm.diagnostics.sensitivity", "how much a Phone run's networks follow the audio"),
    "stage2": Study("ppsmm.diagnostics.stage2", "stage-2 recipes from one reference, on validation seeds", "pps"),
    "schedules": Study("ppsmm.diagnostics.schedules", "steering schedules x gammas on validation seeds", "pps"),
    "train-step": Study("ppsmm.benchmarks.train_step", "where a proxy training step spends its time"),
    "lora-step": Study("ppsmm.benchmarks.lora_step", "the cost of one LoRA-MM training step", "lora-mm"),
    "encoder-cost": Study("encoders.benchmark", "CPU cost of every registered encoder"),
    "base-latency": Study("ppsmm.bases.latency", "base chunk latency, local against served"),
    "steered-latency": Study("ppsmm.methods.pps.latency", "steered chunk latency against the base alone", "pps"),
    "curves": Study("ppsmm.plots.curves", "a run's training curves (loss, learning rate, gradient norm per stage) "
                    "from its losses.jsonl as a PNG"),
    "plot-bases": Study("ppsmm.plots.bases", "compare base checkpoints task by task from their evaluations"),
    "plot-probe": Study("ppsmm.plots.probe", "the probe's curve over training layouts as a figure"),
    "export-backbone": Study("ppsmm.pretrained_backbone", "export a suite-trained policy's RGB backbones for "
                             "the proxies"),
    "audio-ceiling": Study("tasks.audio_ceiling", "how well the first audio window names the ringing phone"),
    "pictures": Study("tasks.pictures", "a task's sensors side by side as a PNG"),
}
for _name, _study in _BUILTIN.items():
    STUDIES.register(_name)(_study)
