"""report.py's text: the markdown tables (the answer per env, the scores beside the paper's, env data and FLOPs,
the plasticity metrics, the training signals) and the CSV files.

TRY NOT TO MODIFY.
"""

import csv
from collections import defaultdict
from typing import Dict, List, Optional, Tuple

import numpy as np

import plasticity as pl
from plad_utils.report_runs import DENSE, PAPER_ROW, PAPER_SEED_COUNT, PLASTICITY_METRICS, SIGNAL_NAMES, TRAINING_SIGNALS
from plad_utils.report_scores import (ANSWERS, REACHED_TOLERANCE, SENTENCES, Cell, dense_cells, format_key, logged_mean,
                                      mean_std, method_rank, outcome, spread)
from plad_utils.safe_files import save_atomic
from sweep import METHODS, PAPER_STEPS


def sparsity_text(c: "Cell") -> str:
    """The sparsity a sparse cell's networks had at the step its headline is scored at, "actor / critic"."""
    actor, critic = c.scored_sparsity
    return "-" if c.sparsity is None or not (np.isfinite(actor) and np.isfinite(critic)) else f"{actor:.3f} / {critic:.3f}"


def short_of_target(c: "Cell") -> bool:
    """The networks were sparser than the target by less than REACHED_TOLERANCE at the step scored (or denser)."""
    actor, critic = c.scored_sparsity
    return c.sparsity is not None and np.isfinite(actor) and np.isfinite(critic) and \
        c.sparsity - (actor + critic) / 2 > REACHED_TOLERANCE


def cell_text(cell: Optional[Cell], paper: Optional[tuple], protocol: str = "") -> str:
    """A cell's headline (at equal env data where it took more than dense SAC, its counted score beside it,
    labelled), the sparsity its networks had at the step scored (actor / critic), and the paper's value with its protocol where
    this one differs (`protocol`)."""
    n = 0 if cell is None else len(cell.seeds)
    if cell is None:
        ours = "-"
    elif not np.all(np.isfinite(cell.normalized)):
        ours = f"no dense reference (n={n})"
    elif not np.all(np.isfinite(cell.scores)):
        ours = f"no evaluation at equal data (n={n}; counted {mean_std(*cell.counted, n)})"
    else:
        ours = f"{mean_std(cell.mean, cell.std, n)} (n={n})" + (f" (counted {mean_std(*cell.counted, n)})"
                                                                  if cell.more_data else "")
    if cell is not None and sparsity_text(cell) != "-":  # (the sparsity at the step scored, not the target)
        ours += f" (sparsity {sparsity_text(cell)})"
    return ours + (f" [paper {paper[1]:.1f} ± {paper[2]:.1f}{protocol}]" if paper else "")


def paper_protocol(cell: Optional[Cell]) -> str:
    """Beside a paper value: the paper's horizon and seed count where the cell's are fewer ("" where they match)."""
    if cell is None:
        return ""
    factor = METHODS[cell.method].steps_factor if cell.method in METHODS else 1
    steps, n = PAPER_STEPS * factor, len(cell.seeds)
    return "" if cell.steps >= steps and n >= PAPER_SEED_COUNT else f" at {steps // 1_000_000}M, {PAPER_SEED_COUNT} seeds"


def protocol_note(cells: Dict[tuple, Cell]) -> str:
    """The report's first lines where its runs are shorter than the paper's or have fewer seeds."""
    steps = sorted({c.steps for c in cells.values()})
    seeds = sorted({len(c.seeds) for c in cells.values()})
    if not cells or (steps[0] >= PAPER_STEPS and seeds[0] >= PAPER_SEED_COUNT):
        return ""
    runs = (f"{'/'.join(f'{s:,}' for s in steps)} steps per run and {'/'.join(map(str, seeds))} "
            f"seed{'s' if seeds != [1] else ''} per cell")
    return (f"**Not the paper's protocol: {runs}; the paper's runs are {PAPER_STEPS:,} steps (RLx2 (3M): 3M) with "
            f"{PAPER_SEED_COUNT} seeds.** Each paper value printed beside a cell says so; these scores say how fast each "
            f"method learns at this horizon, not the paper's final performance.\n")


def markdown_tables(cells: Dict[tuple, Cell], paper: dict, paper_table1: dict) -> str:
    """Tables 2-5's layout per env (rows = methods, columns = sparsities) and Table 1's (rows = method and
    sparsity, columns = envs), plus dense SAC's raw final returns."""
    out = []
    envs = sorted({c.env for c in cells.values()})
    sparse = [c for c in cells.values() if c.sparsity is not None]
    dense = dense_cells(cells)
    steps = sorted({c.steps for c in cells.values()})
    out.append(f"Final performance as % of dense SAC on the same env (mean ± std over seeds, n seeds), at equal "
               f"environment data: where a cell's runs took more env steps than dense SAC's (the reference reading's "
               f"refills after each memory reset), each is scored at its last evaluation by which it had taken no more, "
               f"and its score at the counted step follows, labelled \"counted\". [paper] = the paper's value for that "
               f"cell. Steps per run: {', '.join(map(str, steps))}.\n")
    rows = sorted({(c.method, c.variant) for c in sparse}, key=lambda mv: (method_rank(mv[0]), mv[1]))
    for env in envs:
        sparsities = sorted({c.sparsity for c in sparse if c.env == env})
        if not sparsities:
            continue
        out.append(f"### {env} (Tables 2-5 layout)\n")
        out.append("| method | " + " | ".join(f"{s:g}" for s in sparsities) + " |")
        out.append("|---|" + "---|" * len(sparsities))
        for method, variant in rows:
            line = [cell_text(cells.get((env, method, s, variant)), paper.get((env, PAPER_ROW.get(method, method), s))
                              if not variant else None, paper_protocol(cells.get((env, method, s, variant))))
                    for s in sparsities]
            if any(not t.startswith("-") for t in line):
                out.append(f"| {method}{' [' + variant + ']' if variant else ''} | " + " | ".join(line) + " |")
        out.append("")
    if sparse:
        out.append("### All envs (Table 1 layout)\n")
        out.append("| method | sparsity | " + " | ".join(envs) + " |")
        out.append("|---|---|" + "---|" * len(envs))
        for method, variant in rows:
            for s in sorted({c.sparsity for c in sparse if c.method == method and c.variant == variant}):
                line = [cell_text(cells.get((env, method, s, variant)),
                                  paper_table1.get((env, PAPER_ROW.get(method, method), s)) if not variant else None,
                                  paper_protocol(cells.get((env, method, s, variant))))
                        for env in envs]
                out.append(f"| {method}{' [' + variant + ']' if variant else ''} | {s:g} | " + " | ".join(line) + " |")
        out.append("")
    controls = sorted({c.method for c in cells.values() if c.sparsity is None and c.method not in (DENSE, "dqn-dense")})
    if controls:
        out.append("### Dense controls, % of dense SAC (dense-layernorm: the reference reading's LayerNorms, no pruning, "
                   "no reset)\n")
        out.append("| method | " + " | ".join(envs) + " |\n|---|" + "---|" * len(envs))
        for method in controls:
            line = [cell_text(next((c for c in cells.values() if (c.env, c.method, c.sparsity) == (env, method, None)), None),
                              None) for env in envs]
            out.append(f"| {method} | " + " | ".join(line) + " |")
        out.append("")
    out.append(env_data_table(cells))
    if dense:
        out.append("### Dense SAC, raw final return (the 100% of each env)\n")
        out.append("| env | mean ± std | seeds | steps |\n|---|---|---|---|")
        for env, c in sorted(dense.items()):
            std = float(np.std(c.finals, ddof=1)) if len(c.finals) > 1 else float("nan")
            out.append(f"| {env} | {mean_std(np.mean(c.finals), std, len(c.finals))} | {len(c.seeds)} | {c.steps} |")
        out.append("")
    return "\n".join(out)


def cell_label(c: Cell) -> str:
    return c.method + (f" {c.sparsity:g}" if c.sparsity is not None else "") + (f" [{c.variant}]" if c.variant else "")


def sorted_cells(cells: Dict[tuple, Cell]) -> List[Cell]:
    return sorted(cells.values(), key=lambda c: (c.env, method_rank(c.method), c.sparsity or 0.0, c.variant))


def answer_table(cells: Dict[tuple, Cell], cis: Dict[tuple, Tuple[float, float]]) -> str:
    """The report's first table: per env, each method against dense SAC at equal env data (where it took more),
    with its horizon, seed count and 95% CI, and what the CI says."""
    dense = dense_cells(cells)
    rows = [c for c in sorted_cells(cells) if c.method != DENSE and c.env in dense and np.isfinite(c.scores).all()]
    if not rows:
        return ""
    out = ["### Against dense SAC, per env\n",
           "Each method's final performance in % of dense SAC on the same env: at equal env data where its runs took "
           "more env steps than dense SAC's, else at the counted step. Mean ± std over seeds; the 95% CI is Welch's "
           "t-interval of the ratio of the two methods' means, dense SAC's spread included (docs/implementation-notes.md"
           ", \"A cell against dense SAC\").\n",
           "| env | method | steps | seeds | scored at | sparsity there (actor / critic) | % of dense SAC | 95% CI | "
           "against dense SAC | dense SAC's return (the 100%) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    seeds = lambda n: f"{n} seed{'' if n == 1 else 's'}"  # noqa: E731
    said = defaultdict(list)  # env -> each cell's answer in words, for the sentence under the table
    for c in rows:
        low, high = cis[(c.env, c.method, c.sparsity, c.variant)]
        found = outcome((low, high))
        ci = f"[{low:.1f}, {high:.1f}]" if found != "none" else "-"
        out.append(f"| {c.env} | {cell_label(c)} | {c.steps} | {len(c.seeds)} | "
                   f"{'equal data' if c.more_data else 'counted step'} | {sparsity_text(c)} | "
                   f"{mean_std(c.mean, c.std, len(c.seeds))} | {ci} | "
                   f"{ANSWERS[found]} | {dense_return(dense[c.env])} |")
        said[c.env].append(f"{cell_label(c)} {SENTENCES[found]} ({c.mean:.1f}%{' at equal data' if c.more_data else ''}"
                           f"{'' if found == 'none' else ', 95% CI ' + ci}, {seeds(len(c.seeds))} against "
                           f"{len(dense[c.env].finals)}"
                           + (f"; scored at sparsity {sparsity_text(c)}, short of its {c.sparsity:g}" if short_of_target(c)
                              else "") + ")")
    out.append("\nThe answer per env, in one sentence (the % of dense SAC, its 95% CI, the seeds against dense SAC's):\n")
    for env, words in sorted(said.items()):
        steps = sorted({c.steps for c in rows if c.env == env})
        out.append(f"- **{env}**, {' / '.join(map(str, steps))} steps: " + "; ".join(words) + ".")
    return "\n".join(out) + "\n"


def dense_return(c: Cell) -> str:
    """Dense SAC's raw final return on an env, mean ± std (n seeds): the 100% of its "% of dense SAC"."""
    return f"{mean_std(float(np.mean(c.finals)), spread(c.finals), len(c.finals))} ({len(c.finals)} seed{'s' * (len(c.finals) != 1)})"


def env_data_table(cells: Dict[tuple, Cell]) -> str:
    """Per cell, the env steps its runs took: a "% of dense SAC" compares equal data only where they match
    (the reference reading's refills after each memory reset are taken outside the step counter); and the
    training FLOPs they spent."""
    dense = dense_cells(cells)
    out = ["### Environment data and training compute per cell\n",
           "Env steps each run took by the step scored: the counted steps plus those taken outside the counter "
           "(charts/extra_env_steps: the reference reading's refill after every memory reset). A \"% of dense SAC\" "
           "compares equal data only where that column is 100%. Training FLOPs: charts/train_flops by the step "
           "scored, the sparse-training papers' count (docs/implementation-notes.md, \"Training FLOPs\"), the mean "
           "over the runs that logged it (it does not depend on the seed); - where none did (runs from before "
           "the count).\n",
           "Where a cell took more env data than dense SAC, its score is also given at equal data: each run at its last "
           "evaluation by which it had taken no more env steps than dense SAC's counted steps (the counted step of that "
           "evaluation in brackets), in % of dense SAC (mean ± std over seeds).\n",
           "| env | method | counted steps | env steps taken (mean) | % of dense SAC's | % of dense SAC: counted / at equal data "
           "| sparsity there (actor / critic) | training FLOPs (mean) | % of dense SAC's |",
           "|---|---|---|---|---|---|---|---|---|"]
    percent = lambda x, ref: f"{100.0 * x / ref:.1f}%" if np.isfinite(x) and np.isfinite(ref) else "-"  # noqa: E731
    for c in sorted_cells(cells):
        ref = dense.get(c.env)
        taken, flops = float(np.mean(c.env_steps)), logged_mean(c.flops)
        counted = np.isfinite(c.flops).sum()  # (the count does not depend on the seed: the runs that logged it suffice)
        shown = "-" if not counted else f"{flops:.3g}" + (f" ({counted} of {len(c.flops)} runs)" if counted < len(c.flops) else "")
        scores = "-" if not np.isfinite(c.counted[0]) else mean_std(*c.counted, len(c.seeds))
        if c.more_data and np.isfinite(c.equal_data).all():
            n = len(c.seeds)
            spread = float(np.std(c.equal_data, ddof=1)) if n > 1 else 0.0
            scores += (f" / {mean_std(float(np.mean(c.equal_data)), spread, n)} "
                       f"({', '.join(str(int(x)) for x in c.equal_data_steps)})")
        where = [c.sparsity_counted] + ([c.sparsity_equal] if c.more_data and np.isfinite(c.equal_data).all() else [])
        sparsities = "-" if c.sparsity is None or where[0] is None or not all(np.isfinite(v).all() for v in where) \
            else " / ".join(f"({np.mean(v[:, 0]):.3f}, {np.mean(v[:, 1]):.3f})" for v in where)
        out.append(f"| {c.env} | {cell_label(c)} | {c.steps} | {taken:.0f} | "
                   f"{percent(taken, np.mean(ref.env_steps)) if ref else '-'} | {scores} | {sparsities} | {shown} | "
                   f"{percent(flops, logged_mean(ref.flops)) if ref else '-'} |")
    return "\n".join(out) + "\n"
PLASTICITY_NAMES = {pl.dormant_tag(0.025): "dormant τ=0.025", pl.dormant_tag(0.0): "dormant τ=0", "srank": "srank",
                    "effective_rank": "eff. rank", "feature_norm": "feature norm", "param_norm": "param norm",
                    "grad_norm": "grad norm", "grown": "grown"}


def plasticity_tables(cells: Dict[tuple, Cell], last_k: int) -> str:
    """Per network, each plasticity metric of each cell at the step scored (the mean of its last K logged
    values), mean ± std over seeds."""
    nets = [n for n in pl.NETWORKS if any(m[1] == n for c in cells.values() for m in c.plasticity)]
    if not nets:
        return ""
    out = [f"## Plasticity\n\nThe field's plasticity metrics (docs/implementation-notes.md#plasticity-metrics) at the "
           f"step scored: the mean of each run's last {last_k} logged values, then mean ± std over seeds. Dormant: "
           "fraction of hidden units; ranks of the last hidden layer's features on a batch; grown: fraction of the "
           "unpruned weights whose magnitude grew over the last --track-wsr-freq steps.\n"]
    for net in nets:
        metrics = [m for m in PLASTICITY_METRICS if any((m, net) in c.plasticity for c in cells.values())]
        out.append(f"### {net}\n")
        out.append("| env | method | " + " | ".join(PLASTICITY_NAMES[m] for m in metrics) + " |")
        out.append("|---|---|" + "---|" * len(metrics))
        for c in sorted_cells(cells):
            if not any((m, net) in c.plasticity for m in metrics):
                continue
            values = []
            for m in metrics:
                v = c.plasticity.get((m, net), np.array([np.nan]))
                v = v[np.isfinite(v)]
                digits = 3 if m.startswith("dormant") or m == "grown" else 1
                values.append("-" if not len(v) else (f"{np.mean(v):.{digits}f}" + (f" ± {np.std(v, ddof=1):.{digits}f}" if len(v) > 1 else "")))
            out.append(f"| {c.env} | {cell_label(c)} (n={len(c.seeds)}) | " + " | ".join(values) + " |")
        out.append("")
    return "\n".join(out)


def signal_tables(cells: Dict[tuple, Cell], last_k: int) -> str:
    """The training signals (Figs. 4 and 24) of each cell at the step scored (the mean of its last K logged
    values), mean ± std over the seeds that logged them."""
    shown = [c for c in sorted_cells(cells) if any(np.isfinite(v).any() for v in c.signals.values())]
    if not shown:
        return ""
    out = [f"## Training stability (Figs. 4 and 24)\n\nAt the step scored: the mean of each run's last {last_k} "
           "logged values (losses every --log-freq steps, the policy distance every --track-wsr-freq), then mean ± std "
           "over seeds; SAC's two critics averaged. Over training: stability.png.\n",
           "| env | method | " + " | ".join(SIGNAL_NAMES[name] for name in TRAINING_SIGNALS) + " |",
           "|---|---|" + "---|" * len(TRAINING_SIGNALS)]
    for c in shown:
        values = []
        for name in TRAINING_SIGNALS:
            v = c.signals[name][np.isfinite(c.signals[name])]
            values.append("-" if not len(v) else f"{np.mean(v):.4g}" + (f" ± {np.std(v, ddof=1):.3g}" if len(v) > 1 else ""))
        out.append(f"| {c.env} | {cell_label(c)} (n={len(c.seeds)}) | " + " | ".join(values) + " |")
    return "\n".join(out) + "\n"


def plasticity_csv_rows(cells: Dict[tuple, Cell]) -> List[dict]:
    rows = []
    for c in sorted_cells(cells):
        for (metric, net), v in sorted(c.plasticity.items()):
            v = v[np.isfinite(v)]
            rows.append({"env": c.env, "method": c.method, "sparsity": "" if c.sparsity is None else c.sparsity,
                         "variant": c.variant, "steps": c.steps, "network": net, "metric": metric, "n": len(v),
                         "mean": float(np.mean(v)) if len(v) else "", "std": float(np.std(v, ddof=1)) if len(v) > 1 else ""})
    return rows


def run_csv_rows(cells: Dict[tuple, Cell]) -> List[dict]:
    """runs.csv: one row per run counted, the scores every cell's mean, std and CI are made of (for one's own
    statistics: rliable wants runs x envs). score is the headline (score_at says which); the others in full."""
    rows = []
    for c in sorted_cells(cells):
        for i, seed in enumerate(c.seeds):
            equal = c.more_data and np.isfinite(c.equal_data[i])
            rows.append({"env": c.env, "method": c.method, "sparsity": "" if c.sparsity is None else c.sparsity,
                         "variant": c.variant, "seed": seed, "steps": c.steps, "final": float(c.finals[i]),
                         "score": float(c.scores[i]), "score_at": "equal data" if c.more_data else "counted step",
                         "score_counted": float(c.normalized[i]),
                         "score_equal_data": float(c.equal_data[i]) if equal else "",
                         "equal_data_step": int(c.equal_data_steps[i]) if equal else "",
                         "env_steps_taken": int(c.env_steps[i])})
    return rows


def write_csv(path: str, cells: Dict[tuple, Cell], paper: dict, cis: Dict[tuple, Tuple[float, float]]):
    rows = []
    for key, c in sorted(cells.items(), key=lambda kv: format_key(kv[0])):
        low, high = cis[key]
        p = paper.get((c.env, PAPER_ROW.get(c.method, c.method), c.sparsity)) if not c.variant else None
        rows.append({"env": c.env, "method": c.method, "sparsity": "" if c.sparsity is None else c.sparsity,
                     "variant": c.variant, "steps": c.steps, "seeds": " ".join(map(str, c.seeds)), "n": len(c.seeds),
                     "final_mean": float(np.mean(c.finals)), "score_mean": c.mean, "score_std": c.std,
                     "score_at": "equal data" if c.more_data else "counted step",
                     "score_ci_low": low if np.isfinite(low) else "", "score_ci_high": high if np.isfinite(high) else "",
                     "normalized_mean": c.counted[0], "normalized_std": c.counted[1],
                     "env_steps_taken": float(np.mean(c.env_steps)),
                     "normalized_equal_data_mean": float(np.mean(c.equal_data)) if np.isfinite(c.equal_data).all() else "",
                     "normalized_equal_data_std": (float(np.std(c.equal_data, ddof=1)) if len(c.seeds) > 1 else 0.0)
                     if np.isfinite(c.equal_data).all() else "",
                     "train_flops": logged_mean(c.flops) if np.isfinite(c.flops).any() else "",
                     "paper_table": p[0] if p else "", "paper_mean": p[1] if p else "", "paper_std": p[2] if p else ""})
    save_atomic(path, to_csv(rows))


def to_csv(rows: List[dict]) -> str:
    import io

    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()
