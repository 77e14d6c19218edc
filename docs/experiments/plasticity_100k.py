"""The tables of plasticity-100k.md from a sweep folder of `sweep.py custom --envs HalfCheetah-v4 Hopper-v4
--methods plad dense dense-layernorm plad-text static --sparsities 0.9 --total-timesteps 100000`.

    python docs/experiments/plasticity_100k.py /work/sweeps/plasticity-100k

1. Returns at equal environment data: each run's score (mean of its last 3 evaluations) at 100k counted
   steps and at the last evaluation by which it had taken at most `--data` env steps in all (the reference
   reading's refills counted), in % of dense SAC's at the same point (the same seed's mean over seeds).
2. The text's PlaD around its memory resets: Q values, return, and the plasticity metrics just before
   each reset, at the end of its 5k paused collection, and 5k after.
   Then, over the seeds that ran, the same in % of dense SAC's mean over those seeds (mean ± std).
3. Sparse from the start (static 0.9) against dense SAC in the first 20k steps: the critic's and the
   actor's dormant ratio and srank.
"""
import glob
import json
import os
import sys

import numpy as np
from tensorboard.backend.event_processing import event_accumulator

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
from plad_utils import report_runs  # noqa: E402


def load(sweep: str) -> dict:
    runs = {}
    for d in sorted(glob.glob(os.path.join(sweep, "runs", "*"))):
        if not os.path.exists(os.path.join(d, "args.json")):
            continue
        if not os.path.exists(os.path.join(d, "done.json")):  # (a run still going, or stopped: not scored)
            print(f"(left out, not finished: {os.path.basename(d)})")
            continue
        args = json.load(open(os.path.join(d, "args.json")))
        acc = event_accumulator.EventAccumulator(d, size_guidance={event_accumulator.SCALARS: 0})
        acc.Reload()
        scalars = {t: (np.array([e.step for e in acc.Scalars(t)]), np.array([e.value for e in acc.Scalars(t)]))
                   for t in acc.Tags()["scalars"]}
        runs[(args["env_id"], report_runs.run_label(args), args["seed"])] = scalars
    return runs


def at(series, step, last_k=1):
    """Mean of the last `last_k` values logged at or before `step` (NaN if none)."""
    steps, values = series
    kept = values[steps <= step]
    return float(kept[-last_k:].mean()) if len(kept) else float("nan")


def taken(scalars, steps):
    extra = scalars.get("charts/extra_env_steps")
    return np.array([s + (at(extra, s) if extra is not None and at(extra, s) == at(extra, s) else 0) for s in steps])


def scores(s, data: int, counted: int) -> tuple:
    """(score at `counted`, score at equal data, the counted step of that evaluation): scores are the mean of
    the last 3 evaluations; equal data = the last evaluation by which the run had taken at most `data` env steps."""
    ev = s["eval/episodic_return"]
    by_data = ev[0][taken(s, ev[0]) <= data]
    last = int(by_data[-1]) if len(by_data) else 0
    return at(ev, counted, 3), at(ev, last, 3), last


def equal_data(runs, data: int, counted: int):
    print(f"\n## Returns at {counted // 1000}k counted steps and at {data // 1000}k env steps taken "
          "(mean of the last 3 evaluations; % of dense SAC's at the same point, same seed)\n")
    print("| env | seed | method | at counted | env steps taken then | % of dense | at equal data (its counted step) | % of dense |")
    print("|---|---|---|---|---|---|---|---|")
    for (env, method, seed), s in sorted(runs.items()):
        ev = s.get("eval/episodic_return")
        dense = runs.get((env, "dense", seed))
        if ev is None or dense is None:
            continue
        end, equal, last = scores(s, data, counted)
        d_end = at(dense["eval/episodic_return"], counted, 3)
        d_equal = at(dense["eval/episodic_return"], data, 3)  # dense SAC: counted = taken
        print(f"| {env} | {seed} | {method} | {end:.0f} | {int(taken(s, [counted])[0]) // 1000}k | {100 * end / d_end:.1f}% "
              f"| {equal:.0f} ({last // 1000}k) | {100 * equal / d_equal:.1f}% |")


def summary(runs, data: int, counted: int):
    """Per env and method, over the seeds that ran: the score at the counted step and at equal data, each in %
    of dense SAC's mean score over the same seeds (as the paper normalizes), mean ± std over seeds."""
    print(f"\n## Over seeds: % of dense SAC's mean over the same seeds, at {counted // 1000}k counted and at "
          f"{data // 1000}k env steps taken (mean ± std over seeds)\n")
    print("| env | method | seeds | at counted | at equal data |")
    print("|---|---|---|---|---|")
    for env in sorted({k[0] for k in runs}):
        for method in sorted({k[1] for k in runs if k[0] == env}):
            seeds = sorted(k[2] for k in runs if k[:2] == (env, method) and (env, "dense", k[2]) in runs)
            if not seeds:
                continue
            ends, equals, d_ends, d_equals = [], [], [], []
            for seed in seeds:
                end, equal, _ = scores(runs[(env, method, seed)], data, counted)
                dense = runs[(env, "dense", seed)]["eval/episodic_return"]
                ends.append(end)
                equals.append(equal)
                d_ends.append(at(dense, counted, 3))
                d_equals.append(at(dense, data, 3))
            cell = lambda v: f"{v.mean():.1f}%" + (f" ± {v.std(ddof=1):.1f}" if len(v) > 1 else "")  # noqa: E731 (report.py's std)
            print(f"| {env} | {method} | {', '.join(map(str, seeds))} | {cell(100 * np.array(ends) / np.mean(d_ends))} "
                  f"| {cell(100 * np.array(equals) / np.mean(d_equals))} |")


METRICS = ("losses/qf1_values", "eval/episodic_return", "plasticity/dormant_tau0.025_critic", "plasticity/dormant_tau0_critic",
           "plasticity/srank_critic", "plasticity/effective_rank_critic", "plasticity/feature_norm_critic",
           "plasticity/grad_norm_critic", "plasticity/dormant_tau0.025_actor", "plasticity/srank_actor",
           "diagnostics/preact_rms/critic/fc2")


def short(tag):
    return tag.split("/", 1)[1]


def around_resets(runs, method="plad-text", interval=20_000, pause=5_000, total=100_000):
    print(f"\n## {method} around its memory resets (every {interval // 1000}k; updates resume {pause // 1000}k after)\n")
    for (env, m, seed), s in sorted(runs.items()):
        if m != method:
            continue
        print(f"\n{env}, seed {seed}; dense SAC's value at the same step in brackets\n")
        dense = runs.get((env, "dense", seed), {})
        points = [(f"{r // 1000}k{label}", r + off) for r in range(interval, total, interval)
                  for label, off in (("-1k", -1000), (f"+{pause // 1000}k", pause), (f"+{2 * pause // 1000}k", 2 * pause))]
        print("| step | " + " | ".join(short(t) for t in METRICS) + " |")
        print("|---|" + "---|" * len(METRICS))
        for label, step in points:
            cells = []
            for t in METRICS:
                v = at(s[t], step) if t in s else float("nan")
                dv = at(dense[t], step) if t in dense else float("nan")
                cells.append(f"{v:.3g} [{dv:.3g}]")
            print(f"| {label} | " + " | ".join(cells) + " |")


def early(runs, method="static", until=20_000):
    print(f"\n## {method} 0.9 against dense SAC in the first {until // 1000}k steps (updates start at 10k)\n")
    tags = ("plasticity/dormant_tau0.025_critic", "plasticity/dormant_tau0_critic", "plasticity/srank_critic",
            "plasticity/dormant_tau0.025_actor", "plasticity/srank_actor", "plasticity/effective_rank_critic")
    for (env, m, seed), s in sorted(runs.items()):
        dense = runs.get((env, "dense", seed))
        if m != method or dense is None:
            continue
        print(f"\n{env}, seed {seed}: {method} / dense\n")
        print("| step | " + " | ".join(short(t) for t in tags) + " |")
        print("|---|" + "---|" * len(tags))
        for step in (11_000, 12_000, 14_000, 16_000, 18_000, 20_000, 30_000, 50_000, 100_000):
            print(f"| {step // 1000}k | " + " | ".join(f"{at(s[t], step):.3g} / {at(dense[t], step):.3g}" if t in s else "-"
                                                         for t in tags) + " |")


if __name__ == "__main__":
    runs = load(sys.argv[1])
    equal_data(runs, data=100_000, counted=100_000)
    summary(runs, data=100_000, counted=100_000)
    around_resets(runs)
    early(runs)
