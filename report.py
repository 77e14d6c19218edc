"""The paper's tables and figures from a folder of runs (a sweep folder, a runs/ folder, or run folders).

    python report.py sweeps/repro                       # -> sweeps/repro/report/: report.md, CSVs, PNGs
    python report.py sweeps/fig5 --last-evals 5         # "final performance" = mean of the last 5 evaluations
    python report.py sweeps/repro --at-step 50000       # every run as it was at step 50000 (unfinished ones too)
    python report.py sweeps/study --at-common-step      # a study part-way: each env at the step all its runs reached

Each run is read from its args.json and its TensorBoard events (eval/episodic_return). Runs are
grouped by env, method, target sparsity and any other flag that differs between runs of the same
env, method and sparsity. A cell's score is each seed's final performance divided by the mean final
performance of dense SAC on the same env (%), reported as mean ± std over seeds with the seed count,
and the paper's own value beside it where the paper has that cell (plad_utils/paper_results.csv, Tables 1-5).
Where a cell took more env data than dense SAC (the reference reading's refills), its score is at equal
data. The first table answers per env whether each method is below, above or not told apart from dense
SAC, by a 95% CI (Welch's t-interval of the ratio of means), and says it under the table in one sentence per
env. runs.csv has every run's scores.
Aggregates across envs use rliable: the IQM of normalized scores with 95% stratified-bootstrap CIs,
and the probability that each PlaD variant improves on each baseline. Beside the scores: the env data and
training FLOPs of each cell, the plasticity metrics, and Figs. 4 and 24's training signals (critic loss,
Q-value, the buffer's policy distance; stability.png over training). Unfinished, failed and missing
runs are listed, never dropped silently; a cell whose runs have different step counts is refused.

Reading order: Args, then main, which loads the runs (plad_utils/report_runs.py), scores them
(plad_utils/report_scores.py: equal data, Welch CIs, rliable aggregates), writes the tables and CSVs
(plad_utils/report_tables.py) and draws the figures (plad_utils/report_plots.py), in the order of the report.
"""

import os
import sys
import tempfile
from dataclasses import dataclass
from typing import Annotated, List, Literal, Optional, Tuple

import numpy as np
import tyro

from plad_utils.cli_help import cli, resolved
from plad_utils.flags import fail
from plad_utils.report_plots import plot_curves, plot_plasticity, plot_sparsity, plot_stability
from plad_utils.report_runs import load_runs, mark_variants, missing_from_sweeps
from plad_utils.report_scores import aggregates, common_step, evaluations_scored, make_cells, paper_values, score_cis, usable
from plad_utils.report_tables import (answer_table, markdown_tables, plasticity_csv_rows, plasticity_tables, protocol_note,
                                      run_csv_rows, signal_tables, to_csv, write_csv)
from plad_utils.safe_files import LinkRefused, refuse_link, save_atomic


@dataclass
class Args:
    folders: Annotated[tyro.conf.Positional[Tuple[str, ...]], tyro.conf.arg(help_behavior_hint="(one or more)")]
    """sweep folders, runs folders or run folders (searched for run folders: those with an args.json)"""
    out: Annotated[Optional[str], resolved("{first folder}/report")] = None
    """folder for report.md, report.csv and the plots"""
    last_evals: int = 3
    """final performance = the mean of a run's last K evaluations (eval/episodic_return); the paper does not
    define it"""
    at_step: Annotated[Optional[int], resolved("finished runs, at their end")] = None
    """score every run as it was at this env step (its evaluations up to it); runs that reached it count
    whether or not they finished"""
    at_common_step: bool = False
    """score every run, finished or not, at the largest evaluation step that all runs of its env have reached
    (each env's cells and its dense SAC at one step, in the tables' steps column): a study part-way, read
    honestly from its sweep folder"""
    bootstrap_reps: int = 2000
    """rliable's stratified-bootstrap resamples for the aggregates' 95% CIs"""
    bootstrap_seed: int = 0
    """seed of the bootstrap (the report is reproducible)"""
    plots: bool = True
    """write the PNGs: curves.png (learning curves), sparsity.png (score against sparsity), plasticity.png and
    stability.png (critic loss, Q-value, policy distance and return over training)"""
    x: Literal["env-steps-taken", "env-steps"] = "env-steps-taken"
    """x axis of curves.png, plasticity.png and stability.png: all env steps taken (with the reference reading's refills
    after each memory reset, which the counter leaves out: equal data lines up), or the counted env steps"""


MAX_BOOTSTRAP_REPS = 100_000  # rliable holds reps x runs scores in memory; 100k resamples are far past what a CI needs


def main(argv: Optional[List[str]] = None) -> str:
    args = cli(Args, args=argv)
    if not args.folders:
        fail("give at least one folder of runs (a sweep folder, a runs/ folder or run folders)")
    if args.last_evals <= 0:
        fail(f"--last-evals must be a positive integer, got {args.last_evals}")
    if args.at_step is not None and args.at_step <= 0:
        fail(f"--at-step must be a positive integer, got {args.at_step}")
    if not 0 < args.bootstrap_reps <= MAX_BOOTSTRAP_REPS:
        fail(f"--bootstrap-reps must be an integer in [1, {MAX_BOOTSTRAP_REPS}], got {args.bootstrap_reps}")
    if not 0 <= args.bootstrap_seed < 2**32:
        fail(f"--bootstrap-seed must be in [0, {2**32 - 1}], got {args.bootstrap_seed}")
    unreadable = []
    records = load_runs(args.folders, unreadable)
    if not records and not unreadable:
        fail(f"no run folders (with an args.json) under {', '.join(args.folders)}")
    if args.at_common_step and args.at_step is not None:
        fail("--at-step and --at-common-step: give one (a step for every run, or each env's common step)")
    mark_variants(records)
    if args.at_common_step:  # each env at the step all its runs have reached: its cells and its dense SAC alike
        ok, left_out, cells, common = [], [], {}, {}
        for env in sorted({r.env for r in records}):
            group = [r for r in records if r.env == env]
            common[env] = common_step(group)
            env_ok, env_left_out = usable(group, common[env] or None)
            ok, left_out = ok + env_ok, left_out + env_left_out
            cells.update(make_cells(env_ok, args.last_evals, common[env] or None))
    else:
        ok, left_out = usable(records, args.at_step)
        cells = make_cells(ok, args.last_evals, args.at_step)  # refuses a mixed cell before anything is written
    counts = [evaluations_scored(r, common[r.env] if args.at_common_step else args.at_step or r.total_timesteps)
              for r in ok]
    out_dir = args.out or os.path.join(args.folders[0], "report")
    try:
        if args.out is None:  # (a given --out is the user's own path; the default is inside the folder read)
            refuse_link(out_dir)
        for name in ("report.md", "report.csv", "aggregates.csv", "plasticity.csv", "runs.csv", "curves.png",
                     "sparsity.png", "plasticity.png", "stability.png"):
            refuse_link(os.path.join(out_dir, name))
        os.makedirs(out_dir, exist_ok=True)
        tempfile.TemporaryFile(dir=out_dir).close()  # can it be written at all (an earlier report stays as it is)
    except LinkRefused as e:
        fail(f"--out {out_dir!r}: {e.strerror}")
    except OSError as e:
        fail(f"--out {out_dir!r} is not a writable folder ({e.strerror})")
    paper = paper_values()
    cis = score_cis(cells)
    if counts and max(counts) < args.last_evals:  # (the header said "the last 1000000" of a mean over 21)
        final = (f"mean of all of a run's evaluations (at most {max(counts)}, fewer than --last-evals {args.last_evals})"
                 + (f" at or before step {args.at_step}" if args.at_step else ""))
    else:
        final = (f"mean of the last {args.last_evals} evaluations" + (f" at or before step {args.at_step}" if args.at_step else "")
                 + (f" (all of a run's where it has fewer: the fewest, {min(counts)})" if counts and min(counts) < args.last_evals
                    else ""))
    final = (final
             + ("; each env at the largest step all its runs have reached (" + ", ".join(
                 f"{env} {step}" for env, step in common.items()) + "), finished or not" if args.at_common_step else ""))
    text = [f"# Report: {', '.join(args.folders)}\n", protocol_note(cells), f"Final performance = {final} (eval/episodic_return, "
            f"deterministic policy). {len(ok)} runs counted.\n", answer_table(cells, cis),
            markdown_tables(cells, paper, paper_values(prefer_table1=True))]
    agg_text, agg_rows = aggregates(cells, args.bootstrap_reps, args.bootstrap_seed) if cells else ("", [])
    text.append(agg_text)
    not_counted = [f"{os.path.relpath(path)}: {why}" for path, why in unreadable]
    not_counted += [f"{os.path.relpath(r.path)}: {why}" for r, why in left_out] + missing_from_sweeps(args.folders, records)
    no_dense = sorted({c.env for c in cells.values() if not np.all(np.isfinite(c.normalized))})
    if no_dense:
        not_counted += [f"env {env}: no finished dense SAC run to normalize by" for env in no_dense]
    text.append(plasticity_tables(cells, args.last_evals))
    text.append(signal_tables(cells, args.last_evals))
    text.append("### Not counted\n\n" + ("\n".join(f"- {line}" for line in not_counted) if not_counted else "none") + "\n")
    report = "\n".join(text)
    written = []
    try:  # each file whole or not at all (save_atomic); a full disk is one line, not a traceback
        save_atomic(os.path.join(out_dir, "report.md"), report)
        write_csv(os.path.join(out_dir, "report.csv"), cells, paper, cis)
        save_atomic(os.path.join(out_dir, "aggregates.csv"), to_csv(agg_rows))
        save_atomic(os.path.join(out_dir, "plasticity.csv"), to_csv(plasticity_csv_rows(cells)))
        save_atomic(os.path.join(out_dir, "runs.csv"), to_csv(run_csv_rows(cells)))
        if args.plots and ok:  # (no run to plot: no empty figure)
            plot_curves(ok, os.path.join(out_dir, "curves.png"), args.at_step, args.x)
            plot_sparsity(cells, os.path.join(out_dir, "sparsity.png"))
            written = ["curves.png", "sparsity.png"]
            if plot_plasticity(ok, os.path.join(out_dir, "plasticity.png"), args.at_step, args.x):
                written.append("plasticity.png")
            if plot_stability(ok, os.path.join(out_dir, "stability.png"), args.at_step, args.x):
                written.append("stability.png")
    except OSError as e:
        fail(f"--out {out_dir!r}: the report cannot be written ({e.strerror})")
    print(report)
    print(f"written to {out_dir}/: report.md, report.csv, aggregates.csv, plasticity.csv, runs.csv"
          + "".join(f", {w}" for w in written)
          + ("" if ok else " (no run could be counted: see Not counted)"))
    return out_dir


if __name__ == "__main__":
    main(sys.argv[1:])
