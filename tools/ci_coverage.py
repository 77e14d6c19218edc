"""How often does a 95% CI of "% of dense SAC" hold the true value, at the seed counts a study has?

Simulated cells: n seeds of a method and n of dense SAC, each run's score normal around its method's mean, the
method's true value `--ratio` x 100% of dense SAC. For each trial, report_scores.score_ci (Welch's t-interval of the ratio
of means, the report's first table) and a 95% percentile bootstrap of the same ratio (each method's seeds resampled
on their own, as rliable resamples runs), and whether each holds the true value.

    python tools/ci_coverage.py                     # 3 and 5 seeds, 2000 trials each (about 30 s)
    python tools/ci_coverage.py --aggregates --seeds 3 5 10 --trials 300   # the report's rliable intervals

--aggregates: simulated studies of 3 envs (each env's runs normal around its own mean, in % of dense SAC, as the
100k study's cells), and how often rliable's 95% stratified-bootstrap CI (report_scores.aggregates' call) holds the true
IQM of the envs' score distribution, and the true probability that a run of one method beats a run of another.
"""

import argparse
import os
import sys
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from plad_utils import report_scores  # noqa: E402


def bootstrap_ci(x: np.ndarray, d: np.ndarray, reps: int, rng) -> tuple:
    ours = x[rng.integers(0, len(x), size=(reps, len(x)))].mean(axis=1)
    theirs = d[rng.integers(0, len(d), size=(reps, len(d)))].mean(axis=1)
    return tuple(np.percentile(100.0 * ours / theirs, [2.5, 97.5]))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[3, 5], help="seeds per method")
    parser.add_argument("--trials", type=int, default=2000, help="simulated cells per seed count")
    parser.add_argument("--ratio", type=float, default=1.0, help="the method's true mean over dense SAC's")
    parser.add_argument("--cv-dense", type=float, default=0.15, help="dense SAC's std over its mean (Walker2d: 0.12)")
    parser.add_argument("--cv", type=float, default=0.30, help="the method's std over dense SAC's mean")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    parser.add_argument("--aggregates", action="store_true", help="rliable's IQM and P(X > Y) intervals instead")
    args = parser.parse_args(argv)
    if args.aggregates:
        print(f"3 envs, (mean, std) in % of dense SAC {ENVS} (and {OTHER} for P(X > Y)); {args.trials} trials per row, "
              f"{args.reps} resamples")
        print("| runs per env | IQM's 95% CI: covers | median width | P(X > Y)'s 95% CI: covers | median width |")
        print("|---|---|---|---|---|")
        for n in args.seeds:
            c = aggregate_coverage(n, args.trials, args.reps)
            print(f"| {n} | {100 * c['iqm'][0]:.1f}% | {c['iqm'][1]:.1f} | {100 * c['poi'][0]:.1f}% | {c['poi'][1]:.2f} |",
                  flush=True)
        return
    print(f"true value {100 * args.ratio:.0f}% of dense SAC; dense SAC's std {args.cv_dense:.2f} of its mean, the "
          f"method's {args.cv:.2f}; {args.trials} trials per row")
    print("| seeds of each | Welch (report_scores.score_ci): covers | median width | percentile bootstrap: covers | median width |")
    print("|---|---|---|---|---|")
    for n in args.seeds:
        c = coverage(n, args.trials, args.ratio, args.cv_dense, args.cv, args.reps)
        print(f"| {n} | {100 * c['welch'][0]:.1f}% | {c['welch'][1]:.1f} | {100 * c['boot'][0]:.1f}% | {c['boot'][1]:.1f} |")


ENVS = ((100.0, 35.0), (80.0, 40.0), (110.0, 20.0))  # (mean, std) per env, in % of dense SAC: the 100k study's plad
OTHER = ((95.0, 25.0), (70.0, 40.0), (120.0, 30.0))  # ... and its plad-refill-10k, for P(X > Y)


def aggregate_coverage(n: int, trials: int, reps: int, seed: int = 0) -> dict:
    """{"iqm": (fraction of trials whose 95% CI holds the true IQM, median width in %), "poi": (the same for
    P(X > Y), width in probability)} for studies of n runs per env of ENVS (and of OTHER)."""
    from scipy import stats

    rng = np.random.default_rng(seed)
    population = np.concatenate([rng.normal(m, s, 400_000) for m, s in ENVS])  # (equal weight per env, as the IQM's)
    low, high = np.percentile(population, [25, 75])
    true_iqm = population[(population >= low) & (population <= high)].mean()
    true_poi = np.mean([stats.norm.cdf((mx - my) / np.hypot(sx, sy)) for (mx, sx), (my, sy) in zip(ENVS, OTHER)])
    hits, widths = {"iqm": [], "poi": []}, {"iqm": [], "poi": []}
    from rliable import metrics

    for t in range(trials):
        x = np.stack([rng.normal(m, s, n) for m, s in ENVS], axis=1) / 100.0
        y = np.stack([rng.normal(m, s, n) for m, s in OTHER], axis=1) / 100.0
        (_, iqm_ci) = report_scores.seeded_interval_estimates({"x": x}, lambda a: np.array([metrics.aggregate_iqm(a)]), reps, t)
        (_, poi_ci) = report_scores.seeded_interval_estimates({"xy": (x, y)}, report_scores.probability_of_improvement, reps, t)
        for name, (lo, hi), truth in (("iqm", (100 * iqm_ci["x"][0][0], 100 * iqm_ci["x"][1][0]), true_iqm),
                                      ("poi", np.ravel(poi_ci["xy"])[:2], true_poi)):
            hits[name].append(lo <= truth <= hi)
            widths[name].append(hi - lo)
    return {name: (float(np.mean(hits[name])), float(np.median(widths[name]))) for name in hits}


def coverage(n: int, trials: int, ratio: float, cv_dense: float, cv: float, reps: int, seed: int = 0) -> dict:
    """{"welch": (fraction of trials whose CI holds the true value, median width), "boot": (the same)}."""
    rng = np.random.default_rng(seed)
    truth = 100.0 * ratio
    hits, widths = {"welch": [], "boot": []}, {"welch": [], "boot": []}
    for _ in range(trials):
        d = rng.normal(100.0, 100.0 * cv_dense, n)
        x = rng.normal(truth, 100.0 * cv, n)
        mean_d = d.mean()  # (as make_cells normalizes: by dense SAC's mean)
        cell, dense = SimpleNamespace(scores=x / mean_d * 100), SimpleNamespace(normalized=d / mean_d * 100)
        for name, (low, high) in (("welch", report_scores.score_ci(cell, dense)), ("boot", bootstrap_ci(x, d, reps, rng))):
            hits[name].append(low <= truth <= high)
            widths[name].append(high - low)
    return {name: (float(np.mean(hits[name])), float(np.median(widths[name]))) for name in hits}


if __name__ == "__main__":
    main()
