"""Paired comparison of two closed-loop rows on the same seeds (the studies' `*.jsonl`): seeds only A wins, only B
wins, and the one-sided exact McNemar p that A is better, for success and for "any marble placed".

    python results/cloud-backbone/paired.py marble-peaks-1k/lr3-aug/alone.jsonl marble-pointnet-1k/lr3-aug/alone.jsonl
"""
from __future__ import annotations

import json
import sys
from math import comb


def outcomes(path: str) -> dict[int, tuple[bool, bool]]:
    rows = [json.loads(line) for line in open(path)][1:]  # the first line is the key
    return {r["seed"]: (bool(r["success"]), not r["outcome"].startswith("0 of")) for r in rows}


def mcnemar(a: dict, b: dict, i: int) -> tuple[int, int, float]:
    seeds = sorted(set(a) & set(b))
    won = sum(a[s][i] and not b[s][i] for s in seeds)
    lost = sum(b[s][i] and not a[s][i] for s in seeds)
    n = won + lost
    return won, lost, sum(comb(n, k) for k in range(won, n + 1)) / 2 ** n if n else 1.0


if __name__ == "__main__":
    a, b = outcomes(sys.argv[1]), outcomes(sys.argv[2])
    for i, name in enumerate(("success", "any marble placed")):
        won, lost, p = mcnemar(a, b, i)
        print(f"{name}: {won} seeds only A, {lost} only B, one-sided exact McNemar p = {p:.3g}")
