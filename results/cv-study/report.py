#!/usr/bin/env python3
"""Collects the control-variate study's learning runs into one table.

Reads every `curves/<variant>/runs/<env>-<algo>-s<seed>/metrics.csv` that the `table1`
harness wrote (one harness output per variant) and prints, per task and variant, the
iterations and environment steps to the task's threshold on the batch return (median [range]
over seeds, with how many seeds reached), the evaluation's iterations, and the medians of the
estimator's diagnostics. With --quality, it prints instead the gradient-quality tables from `quality-<task>.csv`
(written by the `gradient-quality` binary): per checkpoint and batch size, each estimator's
cosine of one batch's gradient to the independent reference, then of its search direction.

Usage: python3 results/cv-study/report.py [--out FILE] [--quality]
"""
import argparse
import re
import csv
import glob
import os
import statistics

HERE = os.path.dirname(os.path.abspath(__file__))
THRESHOLDS = {"Swimmer-v5": 90.0, "Reacher-v5": -7.0, "Hopper-v5": 2000.0, "Walker2d-v5": 2500.0}


def read(path):
    rows = list(csv.DictReader(open(path)))
    return rows


def num(r, k):
    try:
        v = float(r.get(k, "nan"))
    except ValueError:
        return float("nan")
    return v


def first_reach(rows, col, thr):
    for r in rows:
        v = num(r, col)
        if v == v and v >= thr:
            return int(float(r["step"])), num(r, "charts/env_steps")
    return None, None


def cell(vals, n):
    hit = [v for v in vals if v is not None]
    if not hit:
        return f"not reached (0/{n})"
    m = statistics.median(hit)
    # the median and range of the seeds that reached; (reached/run) says how many did
    return f"{m:.0f} [{min(hit):.0f}-{max(hit):.0f}] ({len(hit)}/{n})"


def kcell(vals, n):
    hit = [v / 1000 for v in vals if v is not None]
    if not hit:
        return "-"
    return f"{statistics.median(hit):.0f}k [{min(hit):.0f}-{max(hit):.0f}k]"


def med(rows, col):
    vs = [num(r, col) for r in rows]
    vs = [v for v in vs if v == v]
    return statistics.median(vs) if vs else float("nan")


def quality_tables():
    out = []
    for path in sorted(glob.glob(os.path.join(HERE, "quality-*.csv"))):
        rows = read(path)
        if not rows:
            continue
        env = rows[0]["env"]
        refs = [r for r in rows if r["variant"].startswith("reference:")]
        rows = [r for r in rows if not r["variant"].startswith("reference:")]
        names = list(dict.fromkeys(r["variant"] for r in rows))
        for col, what in (("cos_g_ref", "gradient g"), ("cos_x_ref", "search direction x")):
            out.append(f"\n{env}: cos(one batch's {what}, reference), mean over batches\n")
            out.append("| iteration | batch | " + " | ".join(names) + " |")
            out.append("|---|---|" + "---|" * len(names))
            for it in dict.fromkeys(r["iteration"] for r in rows):
                for size in dict.fromkeys(r["batch_steps"] for r in rows):
                    cells = {r["variant"]: num(r, col) for r in rows
                             if r["iteration"] == it and r["batch_steps"] == size}
                    if not cells:
                        continue
                    best = max(cells.values())
                    out.append(f"| {it} | {size} | " + " | ".join(
                        ("**{:.2f}**" if cells.get(n) == best else "{:.2f}").format(cells.get(n, float("nan")))
                        for n in names) + " |")
        out.append(f"\n{env}: the references (first variant, independent batches): "
                   + "; ".join(f"iteration {r['iteration']}: {r['batches']} x {r['batch_steps']} steps, "
                               f"cos to the true mean allowed by their noise g {num(r, 'cos_g_ref'):.2f}, "
                               f"x {num(r, 'cos_x_ref'):.2f}" for r in refs))
    return "\n".join(out) + "\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--quality", action="store_true")
    ap.add_argument("--grid", action="store_true",
                    help="only the batch-size x max-KL grid's variants (<name>-b<N>-kl<M>)")
    args = ap.parse_args()
    if args.quality:
        text = quality_tables()
        if args.out:
            open(args.out, "w").write(text)
        print(text)
        return
    runs = {}
    for path in sorted(glob.glob(os.path.join(HERE, "curves", "*", "runs", "*", "metrics.csv"))):
        variant = path.split(os.sep)[-4]
        if bool(re.search(r"-b\d+-kl\d+$", variant)) != args.grid:
            continue
        run = path.split(os.sep)[-2]
        env, algo, seed = run.rsplit("-", 2)
        done = os.path.exists(os.path.join(os.path.dirname(path), "summary.json"))
        runs.setdefault((env, variant), []).append((seed if done else seed + " (running)", read(path)))
    lines = [
        "| task | variant | seeds | iterations to threshold (batch) | env steps to threshold | "
        "iterations (eval) | median k | median eta | median corr | median var ratio |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (env, variant), rs in sorted(runs.items()):
        thr = THRESHOLDS[env]
        its, steps, evals = [], [], []
        for _, rows in rs:
            i, s = first_reach(rows, "charts/episode_return", thr)
            its.append(i)
            steps.append(s)
            evals.append(first_reach(rows, "charts/eval_return", thr)[0])
        allrows = [r for _, rows in rs for r in rows]
        k = med(allrows, "mscv/k")
        lines.append(
            f"| {env} | {variant} | {', '.join(sorted(s.lstrip('s') for s, _ in rs))} | "
            f"{cell(its, len(rs))} | {kcell(steps, len(rs))} | {cell(evals, len(rs))} | "
            f"{k:.1f} | {med(allrows, 'mscv/eta'):.2f} | "
            f"{med(allrows, 'mscv/corr_k' + str(int(k)) if k == k else 'x'):.2f} | "
            f"{med(allrows, 'mscv/var_ratio'):.2f} |"
        )
    if all(r.get("charts/eval_return", "") in ("", "nan") for rs in runs.values() for _, rows in rs for r in rows):
        # no run evaluated: drop the empty column
        lines = ["|".join(c for i, c in enumerate(l.split("|")) if i != 6) for l in lines]
    text = "\n".join(lines) + "\n"
    if args.out:
        open(args.out, "w").write(text)
    print(text)


if __name__ == "__main__":
    main()
