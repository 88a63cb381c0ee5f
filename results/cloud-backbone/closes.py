"""Where a closed-loop row's episodes closed the gripper first: the median table distance to the nearest marble,
and the episodes' grasp outcomes ("closed away from every object", ...), from a study's `*.jsonl`.

    python results/cloud-backbone/closes.py marble-peaks-1k/lr3-aug/alone.jsonl
"""
import json
import statistics
import sys

for path in sys.argv[1:]:
    rows = [json.loads(line) for line in open(path)][1:]  # the first line is the key
    first = [r["detail"]["first_close"]["xy_cm"] for r in rows if r.get("detail", {}).get("first_close")]
    grasps: dict[str, int] = {}
    for r in rows:
        grasp = r.get("detail", {}).get("grasp")
        grasps[grasp] = grasps.get(grasp, 0) + 1
    print(f"{path}: {len(rows)} episodes, {sum(bool(r['success']) for r in rows)} successes; first close "
          f"{statistics.median(first):.1f} cm from the nearest marble (median); {grasps}")
