#!/usr/bin/env python3
"""How far the batch return of healthy runs falls below its best so far, in units of the
progress made (best - first): the evidence that a return rule cannot tell a collapse from a
healthy run's noise. Reads every metrics.csv under results/ (healthy recorded runs).
Usage: python3 results/faults/return-drops.py"""
import collections
import csv
import glob
import os

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
TASKS = ["Hopper", "Walker2d", "Swimmer", "Reacher", "HalfCheetah", "Ant"]
per = collections.defaultdict(list)
for f in sorted(glob.glob(os.path.join(ROOT, "**", "metrics.csv"), recursive=True)):
    try:
        rows = list(csv.DictReader(open(f)))
    except (OSError, csv.Error):
        continue
    if len(rows) < 10 or "charts/episode_return" not in rows[0]:
        continue
    ret = [float(r["charts/episode_return"]) for r in rows
           if r["charts/episode_return"] not in ("", "nan")]
    if len(ret) < 10:
        continue
    task = next((t for t in TASKS if t in f), "other")
    first, best, worst = ret[0], ret[0], 0.0
    for i, x in enumerate(ret):
        best = max(best, x)
        progress = best - first
        # once the run has made some progress: how much of it the batch gave back
        if i > 0 and progress > 0.1 * abs(first) + 1:
            worst = max(worst, (best - x) / progress)
    per[task].append(worst)
print("task      runs  worst drop / progress: max  median")
for task, v in sorted(per.items()):
    v.sort()
    print(f"{task:<9} {len(v):>4}  {v[-1]:>27.2f}  {v[len(v) // 2]:>6.2f}")
