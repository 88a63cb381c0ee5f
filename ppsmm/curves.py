"""Where a stage's training curves go besides its `losses.jsonl`: `ppsmm train --log none|tensorboard`.

`ppsmm.training.train` appends one row per logged step (`{"step", "loss", "lr", "grad_norm", ...}`, docs/cli.md)
to the stage's `losses.jsonl` whatever is asked here. With `tensorboard` the same rows also go to TensorBoard event
files under `RUN/tensorboard/<stage>/`: one folder per stage, so TensorBoard overlays the stages as runs. Logging
changes no weight, so it is no part of a run's key (`ppsmm.methods.run_record.train_key`): the same run with and
without `--log` is the same run. TensorBoard is imported only here and only when asked, so the core imports with
torch alone.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Protocol

CURVE_LOGS = ("none", "tensorboard")
TENSORBOARD_FOLDER = "tensorboard"  # RUN/tensorboard/<stage>/


class Curves(Protocol):
    """An open sink of one stage's logged rows."""

    def write(self, row: Mapping[str, Any]) -> None:
        """One logged row: `step` and the scalars of that step."""

    def close(self) -> None:
        """Flush and release the sink."""


OpenCurves = Callable[[int], Curves]
"""Opens a stage's sink at the step its training starts from (0, or the step of the checkpoint it resumed)."""


def check_log(log: str) -> str:
    """`log` if it names a known sink whose package is installed; otherwise a one-line ValueError naming `--log`."""
    if log not in CURVE_LOGS:
        raise ValueError(f"--log: expected one of {', '.join(CURVE_LOGS)}, got {log!r}")
    if log == "tensorboard":
        _summary_writer()
    return log


def curve_opener(log: str, folder: Path) -> OpenCurves | None:
    """The opener of `log`'s sink for a stage writing into `folder`; None for `none` (only `losses.jsonl`)."""
    if check_log(log) == "none":
        return None
    writer_class = _summary_writer()
    return lambda start: TensorBoardCurves(writer_class(**tensorboard_options(Path(folder), start)))


def tensorboard_options(folder: Path, start: int) -> dict[str, Any]:
    """`SummaryWriter` arguments for a stage starting at step `start`. A resumed stage redoes the steps after its
    checkpoint, which the killed process may have logged already: `purge_step` hides, from the earlier event files,
    every value from step `start + 1` on (as `ppsmm.train_checkpoint.truncate_log` drops them from
    `losses.jsonl`); the new rows go to a new event file beside the old ones."""
    return {"log_dir": str(folder), "purge_step": start + 1 if start else None}


class TensorBoardCurves:
    """Each numeric entry of a row (but `step`) as a TensorBoard scalar of the same name at the row's step."""

    def __init__(self, writer: Any):
        self._writer = writer

    def write(self, row: Mapping[str, Any]) -> None:
        step = int(row["step"])
        for name, value in row.items():
            if name != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
                self._writer.add_scalar(name, float(value), step)
        # Flushed per row, as `losses.jsonl` is: a killed stage leaves every row it logged on disk.
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def _summary_writer() -> type:
    """torch's `SummaryWriter`, or a ValueError saying the tensorboard package is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:  # torch's module raises ImportError when the tensorboard package is absent
        raise ValueError(f"--log tensorboard: needs the tensorboard package, pinned in pyproject.toml "
                         f"(pip install -e .), got ImportError: {err}") from None
    return SummaryWriter
