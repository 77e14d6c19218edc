"""report.py's figures: curves.png (learning curves), sparsity.png (score against sparsity), plasticity.png and
stability.png (training signals), one colour per method in every panel.

TRY NOT TO MODIFY. matplotlib is imported only when a figure is drawn (report.py --no-plots needs none).
"""

from collections import defaultdict
from typing import Dict, List, Optional, Tuple

import numpy as np

import plasticity as pl
from plad_utils.report_runs import DENSE, SIGNAL_NAMES, TRAINING_SIGNALS, RunRecord, env_steps_taken, plasticity_metric, training_signal
from plad_utils.report_scores import Cell, method_rank
from plad_utils.report_tables import PLASTICITY_NAMES
from sweep import METHODS
from plad_utils.safe_files import save_atomic


X_LABELS = {"env-steps": "env steps (counted)", "env-steps-taken": "env steps taken (with the refills outside the counter)"}


def seed_curves(group: List[RunRecord], series, at_step: Optional[int], x: str):
    """(x, mean, std) of one method's seeds, at the steps all of them logged (up to `at_step`);
    `series(r)` is a run's (steps, values). x: the counted steps, or the env steps taken by then
    (the mean over the seeds, which take the same number here)."""
    common = set(series(group[0])[0].tolist())
    for r in group[1:]:
        common &= set(series(r)[0].tolist())
    steps = np.array(sorted(s for s in common if at_step is None or s <= at_step), dtype=np.int64)
    if not len(steps):
        return None
    values = np.stack([series(r)[1][np.searchsorted(series(r)[0], steps)] for r in group])
    xs = steps if x == "env-steps" else np.mean([[env_steps_taken(r, s) for s in steps] for r in group], axis=0)
    return xs, values.mean(0), values.std(0, ddof=1) if len(group) > 1 else np.zeros(len(steps))


def method_groups(records: List[RunRecord], env: str) -> Dict[tuple, List[RunRecord]]:
    """The runs of one env by (method, sparsity, variant), in the tables' order of methods."""
    groups = defaultdict(list)
    for r in records:
        if r.env == env:
            groups[(r.method, r.sparsity, r.variant)].append(r)
    return {key: groups[key] for key in sorted(groups, key=lambda k: (method_rank(k[0]), str(k)))}


def method_colours(methods) -> Dict[Tuple[str, str], str]:
    """One colour per (method, variant) in every panel of every figure, in the tables' order of methods (each panel
    once took its own colour cycle: plad was blue on one env and orange on the next); dense SAC black. `methods`:
    (method, variant) pairs, or run records."""
    import matplotlib

    pairs = {(m.method, m.variant) if isinstance(m, RunRecord) else tuple(m) for m in methods}
    palette = [matplotlib.colors.to_hex(c) for c in matplotlib.colormaps["tab10"].colors + matplotlib.colormaps["Dark2"].colors]
    known = [m for m in METHODS if m != DENSE]  # a method of the paper's tables: the same colour in every report
    colours = {k: palette[known.index(k[0]) % len(palette)] for k in pairs if k[0] in known and not k[1]}
    others = sorted((k for k in pairs if k[0] != DENSE and k not in colours), key=lambda k: (method_rank(k[0]), k[1]))
    free = [c for c in palette if c not in colours.values()] or palette  # (a copy's methods, variants)
    colours.update({k: free[i % len(free)] for i, k in enumerate(others)})
    return {**colours, **{k: "#000000" for k in pairs if k[0] == DENSE}}
SPARSITY_STYLES = ("-", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1)))  # a method's sparsities in one panel, in order


def draw_methods(ax, groups: Dict[tuple, List[RunRecord]], series, at_step: Optional[int], x: str,
                 colours: Dict[Tuple[str, str], str], linewidth=1.0, alpha=0.12, nonnegative=False):
    """One line per method and sparsity (the mean over its seeds that have `series`, a ± std band, cut at 0 for a
    quantity that cannot be negative) in its method's colour, a method's sparsities in the line styles of
    SPARSITY_STYLES; dense SAC dashed black."""
    for key, runs in groups.items():
        method, sparsity, variant = key
        group = [r for r in runs if series(r) is not None]
        curve = seed_curves(group, series, at_step, x) if group else None
        if curve is None:
            continue
        xs, mean, std = curve
        label = method + (f" {sparsity:g}" if sparsity is not None else "") + (f" [{variant}]" if variant else "") + f" (n={len(group)})"
        levels = sorted({k[1] for k in groups if (k[0], k[2]) == (method, variant) and k[1] is not None})
        style = "--" if method == DENSE else SPARSITY_STYLES[levels.index(sparsity) % len(SPARSITY_STYLES)] if levels else "-"
        ax.plot(xs, mean, linestyle=style, color=colours[(method, variant)], label=label, linewidth=linewidth)
        low = np.maximum(mean - std, 0.0) if nonnegative else mean - std
        ax.fill_between(xs, low, mean + std, color=colours[(method, variant)], alpha=alpha)
    ax.xaxis.set_major_formatter(_formatter())


def _steps_label(value, _position) -> str:
    """An axis tick of steps as 250k or 1M: full numbers ran together ("100000120000140000")."""
    return f"{value / 1e6:g}M" if abs(value) >= 1e6 else f"{value / 1e3:g}k" if abs(value) >= 1e3 else f"{value:g}"


def _formatter():
    from matplotlib.ticker import FuncFormatter

    return FuncFormatter(_steps_label)


def plot_curves(records: List[RunRecord], path: str, at_step: Optional[int], x: str = "env-steps-taken"):
    """Fig. 6's layout: per env, eval return against steps (or env steps taken), mean ± std band over
    seeds, one line per method and sparsity, dense SAC dashed. Seeds are averaged at the evaluation
    steps they all have."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs, colours = sorted({r.env for r in records}), method_colours(records)
    fig, axes = plt.subplots(1, len(envs), figsize=(5.5 * len(envs), 4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        draw_methods(ax, method_groups(records, env), lambda r: (r.steps, r.returns), at_step, x, colours, linewidth=1.5,
                     alpha=0.15)
        ax.set_title(env)
        ax.set_xlabel(X_LABELS[x])
        ax.set_ylabel("eval return (deterministic policy)")
        ax.legend(fontsize=7)
    save_figure(fig, path)


# plasticity.png's metrics, the ones a reader needs first (all of PLASTICITY_METRICS are in report.md and plasticity.csv):
# dormant units (Sokar et al.), the feature rank (Kumar et al.), and the weight and gradient norms
PLOTTED_PLASTICITY = (pl.dormant_tag(0.025), "srank", "param_norm", "grad_norm")


def plot_plasticity(records: List[RunRecord], path: str, at_step: Optional[int], x: str) -> bool:
    """One row per env and network, one panel per metric of PLOTTED_PLASTICITY over time, one line per method
    (mean ± std band over seeds). False (nothing written) when no run logged the metrics."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted({(r.env, m[1]) for r in records for m in map(plasticity_metric, r.scalars) if m},
                  key=lambda en: (en[0], pl.NETWORKS.index(en[1])))
    if not rows:
        return False
    colours = method_colours(records)
    fig, axes = plt.subplots(len(rows), len(PLOTTED_PLASTICITY), figsize=(3.8 * len(PLOTTED_PLASTICITY), 2.9 * len(rows)),
                             squeeze=False)
    for (env, net), axrow in zip(rows, axes):
        groups = method_groups(records, env)
        for ax, metric in zip(axrow, PLOTTED_PLASTICITY):
            tag = pl.plasticity_tag(metric, net)
            draw_methods(ax, groups, lambda r: r.scalars.get(tag), at_step, x, colours, nonnegative=True)
            ax.set_title(f"{env} {net}", fontsize=8)
            ax.set_ylabel(PLASTICITY_NAMES[metric], fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        axrow[0].legend(fontsize=6)
    for ax in axes[-1]:
        ax.set_xlabel(X_LABELS[x], fontsize=7)
    save_figure(fig, path)
    return True


def plot_stability(records: List[RunRecord], path: str, at_step: Optional[int], x: str) -> bool:
    """Fig. 4's layout: per env, the critic loss, the Q-value, the policy distance (Fig. 24) and the eval
    return against steps, one line per method (mean ± std band over seeds). False (nothing written) when no
    run logged any of them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r.env for r in records if any(training_signal(r, name) for name in TRAINING_SIGNALS)})
    if not envs:
        return False
    panels = [(SIGNAL_NAMES[name], lambda r, name=name: training_signal(r, name), name != "q_value")
              for name in TRAINING_SIGNALS]  # (a loss and a distance cannot be negative; a Q-value can)
    panels.append(("eval return (deterministic policy)", lambda r: (r.steps, r.returns), False))
    colours = method_colours(records)
    fig, axes = plt.subplots(len(envs), len(panels), figsize=(4.5 * len(panels), 3.2 * len(envs)), squeeze=False)
    for env, axrow in zip(envs, axes):
        groups = method_groups(records, env)
        for ax, (title, series, nonnegative) in zip(axrow, panels):
            draw_methods(ax, groups, series, at_step, x, colours, nonnegative=nonnegative)
            ax.set_title(f"{env}: {title}", fontsize=9)
            ax.set_xlabel(X_LABELS[x], fontsize=8)
            ax.grid(alpha=0.3)
        axrow[0].legend(fontsize=7)
    save_figure(fig, path)
    return True


def plot_sparsity(cells: Dict[tuple, Cell], path: str):
    """Fig. 5's layout: per env, normalized score (% of dense SAC) against target sparsity, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sparse = [c for c in cells.values() if c.sparsity is not None and np.isfinite(c.mean)]
    envs = sorted({c.env for c in sparse})
    if not envs:
        return
    keys = sorted({(c.method, c.variant) for c in sparse}, key=lambda k: (method_rank(k[0]), k[1]))
    palette = method_colours(keys)
    targets = sorted({c.sparsity for c in sparse})
    gap = min(np.diff(targets), default=0.03)  # the methods side by side around each target, not on top of each other
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        for i, (method, variant) in enumerate(keys):
            line = sorted((c for c in sparse if c.env == env and c.method == method and c.variant == variant),
                          key=lambda c: c.sparsity)
            if not line:
                continue
            shift = (i - (len(keys) - 1) / 2) * 0.6 * gap / max(len(keys), 1)
            dotted = method in ("static", "set", "rigl", "rlx2", "rlx2-3m")  # sparse-to-sparse, dotted as in Fig. 5
            ax.errorbar([c.sparsity + shift for c in line], [c.mean for c in line], yerr=[c.std for c in line], capsize=3,
                        linestyle=":" if dotted else "-", marker="o", color=palette[(method, variant)],
                        label=method + (f" [{variant}]" if variant else "") + f" (n={len(line[0].seeds)})")
        ax.axhline(100, color="k", linestyle="--", linewidth=0.8)
        ax.set_xticks(targets)
        ax.set_title(env)
        ax.set_xlabel("target sparsity (methods side by side)")
        ax.set_ylabel("% of dense SAC (at equal env data)\nmean ± std over seeds")
        ax.legend(fontsize=7)
    save_figure(fig, path)


def save_figure(fig, path: str):
    import matplotlib.pyplot as plt

    fig.tight_layout()
    save_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
