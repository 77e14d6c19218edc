"""The tables and figures of halfcheetah-1m.md and ant-100k.md from the sweep folder of `sweep.py custom
--envs ENV --methods dense plad --sparsities 0.9 --seeds 1 --total-timesteps N` (finished or still running).

    python docs/experiments/dense_vs_plad.py /work/sweeps/hc-1m docs/halfcheetah_1m.png
    python docs/experiments/dense_vs_plad.py /work/sweeps/ant-100k docs/ant_100k.png

Per run: the evaluation return at every tenth of the run's counted steps, the sparsity and the env steps taken (the
reference reading's uncounted refills added) at each, the newest evaluation, and its score (mean of
the last 3 evaluations) in % of dense SAC's at the same counted step and at the same env steps taken.
Writes the figure (return against counted steps and against env steps taken).
"""
import glob
import json
import os
import sys

import numpy as np
from tensorboard.backend.event_processing import event_accumulator

def scalars(run_dir: str) -> dict:
    acc = event_accumulator.EventAccumulator(run_dir, size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {t: (np.array([e.step for e in acc.Scalars(t)]), np.array([e.value for e in acc.Scalars(t)]))
            for t in acc.Tags()["scalars"]}


def at(series, step, last_k=1) -> float:
    """Mean of the last `last_k` values logged at or before `step` (NaN if none)."""
    steps, values = series
    kept = values[steps <= step]
    return float(kept[-last_k:].mean()) if len(kept) else float("nan")


def taken(s: dict) -> np.ndarray:
    """Env steps taken by each evaluation's step: counted steps plus the uncounted refills so far."""
    steps = s["eval/episodic_return"][0]
    extra = s.get("charts/extra_env_steps", (np.array([0]), np.array([0.0])))
    return steps + np.array([at(extra, t) if (extra[0] <= t).any() else 0.0 for t in steps])


def main(sweep: str, out: str):
    folders = sorted(glob.glob(os.path.join(sweep, "runs", "*")))
    env_id, seed = os.path.basename(folders[0]).split("__")[0], os.path.basename(folders[0]).split("__")[-1][1:]
    runs = {os.path.basename(d).split("__")[1]: scalars(d) for d in folders}
    total = json.load(open(os.path.join(folders[0], "args.json")))["total_timesteps"]
    marks = list(range(total // 10, total + 1, total // 10))
    print(f"| {env_id}, seed {seed} | " + " | ".join(f"{m // 1000}k" for m in marks) + " | newest |")
    print("|---" * (len(marks) + 2) + "|")
    for name, s in runs.items():
        ev = s["eval/episodic_return"]
        cells = [f"{at(ev, m):.0f}" if ev[0][-1] >= m else "" for m in marks]
        print(f"| {name} | " + " | ".join(cells) + f" | {ev[1][-1]:.0f} at {ev[0][-1] // 1000}k |")
    dense = runs["dense"]["eval/episodic_return"] if "dense" in runs else None
    for name in [n for n in runs if n != "dense" and dense is not None]:
        ev, ev_taken, s = runs[name]["eval/episodic_return"], taken(runs[name]), runs[name]
        print(f"\n{name} in % of dense SAC (scores: mean of the last 3 evaluations), env steps taken, sparsity:")
        for m in [m for m in marks if m <= min(dense[0][-1], ev[0][-1])]:
            equal_data = ev[0][ev_taken <= m][-1]  # the last evaluation by which the run had taken <= m env steps
            sparsity = (f"; sparsity actor {at(s['sparsity/actor'], m):.3f} critic {at(s['sparsity/critic'], m):.3f}"
                        if "sparsity/actor" in s else "")
            print(f"- {m // 1000}k counted: {100 * at(ev, m, 3) / at(dense, m, 3):.1f}%; at {m // 1000}k env steps "
                  f"taken ({equal_data // 1000}k counted): {100 * at(ev, equal_data, 3) / at(dense, m, 3):.1f}%; "
                  f"taken {ev_taken[ev[0] <= m][-1] / 1000:.0f}k{sparsity}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for name, s in runs.items():
        ev = s["eval/episodic_return"]
        axes[0].plot(ev[0] / 1e3, ev[1], label=name)
        axes[1].plot(taken(s) / 1e3, ev[1], label=name)
    for ax, xlabel in zip(axes, ("counted env steps (k)", "env steps taken, refills included (k)")):
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("evaluation return (10 episodes)")
    axes[0].legend()
    fig.suptitle(f"{env_id}, seed {seed}, {total // 1000}k steps: {', '.join(runs)} (plad: 0.9, reference reading)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"\nwrote {out}")


if __name__ == "__main__":
    if len(sys.argv) != 3 or not glob.glob(os.path.join(sys.argv[1], "runs", "*")):
        raise SystemExit("usage: python docs/experiments/dense_vs_plad.py SWEEP_FOLDER (with runs/ in it) OUT.png")
    main(sys.argv[1], sys.argv[2])
