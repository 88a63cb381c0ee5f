"""The probe's curve over training layouts (`ppsmm.diagnostics.probe --curve ... --single`) as a figure: how
many layouts a readout needs to find the ringing phone in a network's tokens, with every phone of a layout ringing
(solid) or one, as in the demos (dashed).

    python -m ppsmm.plots.probe ARM.json [ARM.json ...] --label "50 demos" --label "200 demos" --out curve.png
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SERIES = (("task_proxy", "all", "task proxy, all tokens", "#3b7dd8"),
          ("task_proxy", "audio", "task proxy, audio tokens", "#e07b39"),
          ("spectrogram", "audio", "spectrogram (input)", "#777777"))
"""(network, token group, legend, colour) of each line."""


def _points(curve: Mapping[str, Mapping], network: str, group: str) -> tuple[list[int], list[float]]:
    counts = sorted(curve, key=int)
    return [int(c) for c in counts], [100 * curve[c][network][group]["accuracy"] for c in counts]


def probe_curves(results: Mapping[str, Mapping], out: Path) -> None:
    """One panel per `{label: probe result}` (each with `curve`, optionally `curve_single`): share of held-out rows
    whose ringing phone the readout finds, over the number of training layouts."""
    missing = [label for label, r in results.items() if "curve" not in r]
    if missing:
        raise ValueError(f"probe figure: expected results run with --curve, got none in {missing}")
    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 3.4), sharey=True, squeeze=False)
    for ax, (label, result) in zip(axes[0], results.items()):
        for network, group, name, colour in SERIES:
            for key, style, suffix in (("curve", "-", "every phone ringing"), ("curve_single", "--", "one ringing")):
                if key in result and network in next(iter(result[key].values())):
                    xs, ys = _points(result[key], network, group)
                    ax.plot(xs, ys, style, marker="o", color=colour, label=f"{name}, {suffix}")
        ax.axhline(100 * result["prior"]["accuracy"], color="black", lw=0.8, ls=":", label="prior (no features)")
        ax.set_xscale("log")
        ticks = sorted(int(c) for c in result["curve"])  # from the curve, whichever series were drawn
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.minorticks_off()
        ax.set_xlabel("training layouts (seeds)")
        ax.set_title(f"{label}: {result.get('readout', 'linear')} readout, {len(result['test_seeds'])} test seeds",
                     fontsize=9)
    axes[0][0].set_ylabel("ringing phone found (% of rows)")
    axes[0][0].set_ylim(0, 100)
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="+", type=Path, help="probe result JSONs run with --curve")
    p.add_argument("--label", action="append", default=None, help="a panel's title, once per result in order "
                   "(default: the file names)")
    p.add_argument("--out", type=Path, required=True, help="PNG")
    args = p.parse_args(argv)
    labels = args.label or [r.stem for r in args.results]
    if len(labels) != len(args.results):
        p.error(f"--label: expected {len(args.results)} labels (one per result), got {len(labels)}")
    try:
        probe_curves({lab: json.loads(r.read_text()) for lab, r in zip(labels, args.results)}, args.out)
    except ValueError as exc:
        p.error(str(exc))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
