"""The table and figure of dqn-breakout-300k.md from DQN run folders (finished or still running).

    python docs/experiments/dqn_breakout.py docs/dqn_breakout_300k.png /work/runs36/breakout-dense-s1 /work/runs36/breakout-plad-s1

The DQN script runs no evaluations while training, so the learning curve is the training games'
`charts/episodic_return` (whole games, unclipped, epsilon-greedy as the run acts): per run, the mean
over the games that ended in each window of 25k steps, and beside it the TD loss, the Q-value, the
Q-network's sparsity and the model WSR (Eq. 2, summed over the 5 kernels) as logged.
"""
import os
import sys

import numpy as np

from dense_vs_plad import scalars  # (this folder's reader of a run's TensorBoard scalars)

WINDOW = 25_000


def windows(series, last_step: int):
    """(window ends, mean of the values logged in each window, count) for windows of WINDOW steps."""
    steps, values = series
    ends = np.arange(WINDOW, last_step + 1, WINDOW)
    means, counts = [], []
    for end in ends:
        kept = values[(steps > end - WINDOW) & (steps <= end)]
        means.append(kept.mean() if len(kept) else np.nan)
        counts.append(len(kept))
    return ends, np.array(means), np.array(counts)


def main(png: str, runs: list):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("charts/episodic_return", "training games' return (mean per 25k steps)"),
              ("losses/td_loss", "TD loss"), ("losses/q_values", "Q-value"),
              ("plasticity/wsr", "model WSR (Eq. 2, sum over 5 kernels)"), ("sparsity/q_network", "sparsity")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4))
    for i, run in enumerate(runs):
        s = scalars(run)
        name = os.path.basename(run.rstrip("/"))
        last = int(s["charts/epsilon"][0].max())
        ends, means, counts = windows(s["charts/episodic_return"], last)
        print(f"{name} (to step {last}):")
        print("  return per 25k window: " + ", ".join(f"{e // 1000}k {m:.1f} (n={c})" for e, m, c in zip(ends, means, counts)))
        for tag in ("plasticity/wsr", "plasticity/wsr_mean", "plasticity/grad_shrinkage_mean", "plasticity/overlap",
                    "sparsity/q_network", "charts/memory_resets"):
            if tag in s:
                print(f"  {tag}: " + ", ".join(f"{st // 1000}k {v:.3f}" for st, v in zip(*s[tag]) if st % 50_000 == 0))
        for ax, (tag, title) in zip(axes, panels):
            if tag not in s:
                continue
            if tag == "charts/episodic_return":
                ax.plot(ends, means, marker="o", color=f"C{i}", label=name)
            elif tag.startswith("losses/"):
                e, m, _ = windows(s[tag], last)
                ax.plot(e, m, color=f"C{i}", label=name)
            else:
                ax.plot(*s[tag], marker="." if tag.startswith("plasticity") else None, color=f"C{i}", label=name)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("env steps", fontsize=8)
            ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    print(f"wrote {png}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
