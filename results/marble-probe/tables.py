"""The README's tables from the marble-probe JSONs (mean / median error per marble; share within r, within 2r)."""
import json
import sys
from pathlib import Path

root = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent)
NETS = ["reference", "lr3-aug", "copy-aug", "anchor0.01-aug", "fresh"]
load = lambda net, readout, n: json.loads((root / f"{net}-{readout}-{n}.json").read_text())
cell = lambda r: f"{r['mean_cm']:.1f} / {r['median_cm']:.1f} cm, {r['within_radius']:.0%}, {r['within_2radius']:.0%}"
nets = [n for n in NETS if (root / f"{n}-linear-50.json").exists()]

print("| network | pointcloud token, linear | pointcloud token, rbf | all tokens, linear | all tokens, rbf | "
      "no-pointcloud, rbf | pooled channels won by a marble point (alive) |")
print("|---|---|---|---|---|---|---|")
for net in nets:
    lin, rbf = load(net, "linear", 50), load(net, "rbf", 50)
    p = lin["pooled_by_marbles"]
    print(f"| {net} | {cell(lin['groups']['pointcloud'])} | {cell(rbf['groups']['pointcloud'])} | "
          f"{cell(lin['groups']['all'])} | {cell(rbf['groups']['all'])} | {cell(rbf['groups']['no-pointcloud'])} | "
          f"{p['channels_won']:.0%} ({p['channels_alive']:.0%}) |")
ref = load(nets[0], "linear", 50)
print(f"| *prior (training mean)* | {cell(ref['prior'])} | | | | | |")
print(f"| *cloud geometry (no learning)* | {cell(ref['cloud_geometry'])} | | | | | "
      f"points near a marble: {ref['pooled_by_marbles']['points_near']:.1%} |")
print()
print("| network | readout | 50 layouts | 200 | 500 | 2,000 |")
print("|---|---|---|---|---|---|")
for readout in ("linear", "rbf"):
    for net in nets:
        cells = [cell(load(net, readout, n)["groups"]["pointcloud"]) for n in (50, 200, 500, 2000)]
        print(f"| {net} | {readout} | " + " | ".join(cells) + " |")
print(f"| *prior* | | " + " | ".join(cell(load(nets[0], 'linear', n)["prior"]) for n in (50, 200, 500, 2000)) + " |")
