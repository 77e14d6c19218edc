"""report.py's scores: a run's final performance, the cells (env, method, sparsity, variant) scored against dense
SAC at equal data and at one step, the sparsity at the evaluations scored, the 95% CI of a cell against dense SAC
(Welch's t-interval of the ratio of means), the paper's values, and the rliable aggregates across envs.

TRY NOT TO MODIFY. One definition of each score: the tables, the plots and tools/refresh_results.py read them here.
"""

import csv
import os
from collections import defaultdict
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

import plasticity as pl
from plad_utils.flags import fail
from plad_utils.report_runs import (DENSE, TRAINING_SIGNALS, RunRecord, env_steps_taken, plasticity_metric, script_of,
                                    train_flops, training_signal, value_at)
from sweep import METHODS


PAPER_RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "paper_results.csv")  # Tables 1-5


def final_performance(steps: np.ndarray, returns: np.ndarray, last_evals: int, at_step: Optional[int] = None) -> float:
    """The report's one definition of a run's final performance: the mean of its last `last_evals`
    evaluations (at or before `at_step` if given). NaN if the run has no evaluation there."""
    keep = steps <= at_step if at_step is not None else np.ones(len(steps), dtype=bool)
    values = returns[keep][-last_evals:]
    return float(np.mean(values)) if len(values) else float("nan")


def equal_data_step(r: "RunRecord", data: int) -> int:
    """The counted step of a run's last evaluation by which it had taken at most `data` env steps in all (the
    reference reading's uncounted refills included): where it is scored against dense SAC at equal data. 0 if none."""
    within = [int(s) for s in r.steps if env_steps_taken(r, int(s)) <= data]
    return max(within, default=0)


def final_plasticity(r: "RunRecord", metric: Tuple[str, str], last_k: int, step: int) -> float:
    """A plasticity metric at the end (or at `step`): the mean of its last `last_k` logged values at or
    before it, as final_performance does for the return. NaN if the run never logged it."""
    series = r.scalars.get(pl.plasticity_tag(*metric))
    if series is None:
        return float("nan")
    return final_performance(series[0], series[1], last_k, step)


def final_signal(r: "RunRecord", name: str, last_k: int, step: int) -> float:
    """One of the training signals (TRAINING_SIGNALS) at the end (or at `step`): the mean of its last
    `last_k` logged values at or before it. NaN if the run never logged it."""
    series = training_signal(r, name)
    return float("nan") if series is None else final_performance(series[0], series[1], last_k, step)


@dataclass
class Cell:
    env: str
    method: str
    sparsity: Optional[float]
    variant: str
    steps: int
    seeds: List[int]
    finals: np.ndarray  # per seed
    normalized: np.ndarray  # per seed, % of dense SAC on the env
    env_steps: np.ndarray  # per seed, env steps taken by `steps` (env_steps_taken)
    flops: np.ndarray  # per seed, training FLOPs spent by `steps` (train_flops)
    plasticity: Dict[Tuple[str, str], np.ndarray]  # (metric, network) -> per seed, final_plasticity
    signals: Dict[str, np.ndarray]  # TRAINING_SIGNALS name -> per seed, final_signal (NaN: not logged)
    equal_data: np.ndarray = None  # per seed, final performance at equal env data with dense SAC (equal_data_step)
    equal_data_steps: np.ndarray = None  # per seed, the counted step that score is taken at
    more_data: bool = False  # its runs took more env steps than its env's dense SAC runs by the step scored
    sparsity_counted: np.ndarray = None  # per seed, (actor, critic) sparsity logged by `steps` (network_sparsity)
    sparsity_equal: np.ndarray = None  # per seed, (actor, critic) sparsity by the equal-data step scored

    @property
    def scored_sparsity(self) -> Tuple[float, float]:
        """(actor, critic) sparsity the networks had at the evaluations the headline is scored at, mean over seeds
        (NaN where not logged): at equal data that is an earlier step than the counted one, often short of the
        target (a plad-refill-10k run at 100k is scored at 60-70k, at 0.78-0.84 of a 0.9 target)."""
        values = self.sparsity_equal if self.more_data else self.sparsity_counted
        if values is None or not len(values):
            return float("nan"), float("nan")
        return float(np.mean(values[:, 0])), float(np.mean(values[:, 1]))

    @property
    def scores(self) -> np.ndarray:
        """The cell's headline, per seed, in % of dense SAC: at equal env data where the cell took more env data
        than dense SAC (equal_data), else at the counted step (normalized). Every table, aggregate and plot."""
        return self.equal_data if self.more_data else self.normalized

    @property
    def mean(self) -> float:
        return float(np.mean(self.scores))

    @property
    def std(self) -> float:
        """Sample standard deviation over seeds (ddof=1; 0 for one seed)."""
        return spread(self.scores)

    @property
    def counted(self) -> Tuple[float, float]:
        """(mean, std) in % of dense SAC at the counted step, whatever env data it took."""
        return float(np.mean(self.normalized)), spread(self.normalized)


def spread(values: np.ndarray) -> float:
    """Sample standard deviation over seeds (ddof=1; 0 for one seed)."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def last_evaluation_step(r: RunRecord) -> int:
    """The step of a finished run's last evaluation: the last multiple of its --eval-freq in the run."""
    freq = int(r.args.get("eval_freq") or 0)
    return r.total_timesteps // freq * freq if freq else 0


def common_step(records: List[RunRecord]) -> int:
    """The largest evaluation step every one of `records` that has an evaluation has reached (0 if none has one;
    a run without any is listed under Not counted by usable)."""
    return min((int(r.steps.max()) for r in records if len(r.steps)), default=0)


def usable(records: List[RunRecord], at_step: Optional[int]) -> Tuple[List[RunRecord], List[Tuple[RunRecord, str]]]:
    """The runs that count, and (run, why not) for the others."""
    ok, left_out = [], []
    for r in records:
        reached = int(r.steps.max()) if len(r.steps) else 0
        if not len(r.steps) and script_of(r.args) == "plad_dqn_jax.py":
            left_out.append((r, "a DQN run: no evaluations while training, nothing to score (its analysis: "
                                "wsr_probe.py; docs/dqn-and-probe.md)"))
        elif not len(r.steps):
            left_out.append((r, "no evaluation (eval/episodic_return) in its events"))
        elif not np.isfinite(r.returns[r.steps <= (at_step or r.steps.max())]).all():  # (else "no dense reference")
            bad = r.steps[~np.isfinite(r.returns)]
            left_out.append((r, f"eval/episodic_return is NaN or inf at step {int(bad[0])} (a damaged or edited events file)"))
        elif at_step is None and not r.finished:
            left_out.append((r, f"unfinished (last evaluation at step {reached} of {r.total_timesteps})"))
        elif at_step is None and reached < last_evaluation_step(r):  # finished, but its events stop early
            left_out.append((r, f"finished, but its events end at step {reached}, before its last evaluation at step "
                                f"{last_evaluation_step(r)} (an events file damaged or missing)"))
        elif at_step is not None and reached < at_step:
            left_out.append((r, f"has not reached step {at_step} (last evaluation at step {reached})"))
        else:
            ok.append(r)
    return ok, left_out


def make_cells(records: List[RunRecord], last_evals: int, at_step: Optional[int]) -> Dict[tuple, Cell]:
    """Cells keyed (env, method, sparsity, variant), each normalized by the mean final performance of
    dense SAC on its env. Refuses a cell (or a dense reference) whose runs have different step counts."""
    groups = defaultdict(list)
    for r in records:
        groups[(r.env, r.method, r.sparsity, r.variant)].append(r)
    finals, taken, flops, plasticity, signals, equal, at_equal, nets = {}, {}, {}, {}, {}, {}, {}, {}
    for key, group in groups.items():
        steps = sorted({at_step or r.total_timesteps for r in group})
        if len(steps) > 1:
            fail(f"cell {format_key(key)} mixes runs of {' and '.join(map(str, steps))} steps "
                 f"({', '.join(os.path.basename(r.path) for r in group)}): report them apart or use --at-step")
        group.sort(key=lambda r: r.seed)
        twice = sorted({r.seed for r in group if sum(o.seed == r.seed for o in group) > 1})
        if twice:  # (two copies of one run are one seed, not two: "seeds 2, std 0.0")
            fail(f"cell {format_key(key)} has seed {twice[0]} more than once "
                 f"({', '.join(r.path for r in group if r.seed == twice[0])}): report one of them")
        finals[key] = (steps[0], [r.seed for r in group],
                       np.array([final_performance(r.steps, r.returns, last_evals, at_step) for r in group]))
        taken[key] = np.array([env_steps_taken(r, steps[0]) for r in group])
        flops[key] = np.array([train_flops(r, steps[0]) for r in group])
        metrics = sorted({m for r in group for m in map(plasticity_metric, r.scalars) if m})
        plasticity[key] = {m: np.array([final_plasticity(r, m, last_evals, steps[0]) for r in group]) for m in metrics}
        signals[key] = {name: np.array([final_signal(r, name, last_evals, steps[0]) for r in group]) for name in TRAINING_SIGNALS}
        # at equal data: dense SAC's env data at the step scored is that step (it takes no uncounted steps)
        at_equal[key] = np.array([equal_data_step(r, steps[0]) for r in group])
        nets[key] = (np.array([network_sparsity(r, steps[0], last_evals) for r in group]),
                     np.array([network_sparsity(r, int(e), last_evals) for r, e in zip(group, at_equal[key])]))
        equal[key] = np.array([final_performance(r.steps, r.returns, last_evals, int(s)) if s else float("nan")
                               for r, s in zip(group, at_equal[key])])
    dense = {}
    for (env, method, sparsity, variant), (steps, _, values) in finals.items():
        if method == DENSE:
            if env in dense:
                fail(f"env {env}: more than one dense SAC setting ({variant!r} and another): the normalization would be ambiguous")
            dense[env] = float(np.mean(values))
    dense_steps = {key[0]: steps for key, (steps, _, _) in finals.items() if key[1] == DENSE}
    for key, (steps, _, _) in finals.items():  # (a 3000-step run against a 100k-step dense SAC was "17.4%")
        spec = METHODS.get(key[1].rpartition("/")[2])  # (a copy's methods are named {its exp-name}/{method})
        factor = spec.steps_factor if spec is not None and at_step is None else 1
        if key[0] in dense_steps and key[1] != DENSE and steps != dense_steps[key[0]] * factor:
            fail(f"cell {format_key(key)} is scored at step {steps} and its env's dense SAC at step "
                 f"{dense_steps[key[0]]}: score both at one step (--at-step {min(steps, dense_steps[key[0]])}, or "
                 f"--at-common-step), or report them apart")
    dense_taken = {env: float(np.mean(taken[key])) for key in finals for env in [key[0]] if key[1] == DENSE}
    cells = {}
    for key, (steps, seeds, values) in finals.items():
        env = key[0]
        reference = dense.get(env)
        normalized = values / reference * 100.0 if reference else np.full(len(values), np.nan)
        cells[key] = Cell(env, key[1], key[2], key[3], steps, seeds, values, normalized, taken[key], flops[key],
                          plasticity[key], signals[key],
                          equal[key] / reference * 100.0 if reference else np.full(len(values), np.nan), at_equal[key],
                          more_data=env in dense_taken and float(np.mean(taken[key])) > dense_taken[env],
                          sparsity_counted=nets[key][0], sparsity_equal=nets[key][1])
    return cells


def format_key(key: tuple) -> str:
    env, method, sparsity, variant = key
    return f"{env} / {method}" + (f" @ {sparsity:g}" if sparsity is not None else "") + (f" [{variant}]" if variant else "")


def paper_values(prefer_table1: bool = False) -> Dict[tuple, Tuple[str, float, float]]:
    """(env, method, sparsity) -> (table, mean, std) from paper_results.csv (Tables 1-5, typed from the
    paper). 13 of the 16 cells that Table 1 shares with Tables 2-5 differ between them (most in the
    last digit; Ant PlaD 0.93: 78.4 vs 73.9): Table 1's layout shows Table 1's, the rest Tables 2-5's."""
    out = {}
    with open(PAPER_RESULTS) as f:
        rows = sorted(csv.DictReader(f), key=lambda row: (row["table"] == "Table 1") == prefer_table1)
    for row in rows:  # the preferred table last, so it wins
        out[(row["env"], row["method"], float(row["sparsity"]))] = (row["table"], float(row["mean"]), float(row["std"]))
    return out


def mean_std(mean: float, std: float, n: int) -> str:
    """"mean ± std" over n seeds; one seed has no spread to show (its sample std is undefined)."""
    return f"{mean:.1f} ± {std:.1f}" if n > 1 else f"{mean:.1f}"
REACHED_TOLERANCE = 0.01  # a cell scored where its networks were further than this under the target says so


def network_sparsity(r: "RunRecord", step: int, last_evals: int) -> Tuple[float, float]:
    """(actor, critic) sparsity a run had at the evaluations its score at `step` averages (its last `last_evals` at
    or before it, as final_performance): the mean of the sparsity logged by each. The DQN's one Q-network stands
    in both places; NaN where the run logged none."""
    actor = r.scalars.get("sparsity/actor", r.scalars.get("sparsity/q_network"))
    critic = r.scalars.get("sparsity/critic", r.scalars.get("sparsity/q_network"))
    at = r.steps[r.steps <= step][-last_evals:]
    return tuple(logged_mean(np.array([value_at(t, int(e), float("nan")) for e in at])) if t is not None and len(at)
                 else float("nan") for t in (actor, critic))


def logged_mean(values: np.ndarray) -> float:
    """The mean of the finite values (NaN if none)."""
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if len(finite) else float("nan")
CI_MIN_SEEDS = 2  # a cell's CI against dense SAC needs a spread of it and of dense SAC


def score_ci(cell: Cell, dense: Cell, confidence: float = 0.95) -> Tuple[float, float]:
    """95% CI of a cell's headline in % of dense SAC, R = mean(cell) / mean(dense) x 100, the two methods' seeds
    independent (a seed gives unrelated runs in two methods): the delta method's standard error of a ratio of two
    means, se^2 = (s_cell^2 / n_cell + (R / 100)^2 s_dense^2 / n_dense) (100 / mean(dense))^2 in % units, with
    Student's t at Welch-Satterthwaite's degrees of freedom. It is Welch's t-test turned into an interval (the test
    Colas et al. 2018 advise for comparing RL algorithms over a few seeds), and it holds dense SAC's own spread.
    A percentile bootstrap over a few seeds is narrower than its 95% says (at 3 seeds of each, about half this width).
    (NaN, NaN) where either has fewer than CI_MIN_SEEDS runs, or neither has any spread."""
    from scipy import stats

    x, d = np.asarray(cell.scores, float), np.asarray(dense.normalized, float)
    if min(len(x), len(d)) < CI_MIN_SEEDS or not (np.isfinite(x).all() and np.isfinite(d).all()) or d.mean() <= 0:
        return float("nan"), float("nan")
    ratio = 100.0 * x.mean() / d.mean()
    ours, theirs = x.var(ddof=1) / len(x), (ratio / 100.0) ** 2 * d.var(ddof=1) / len(d)
    if ours + theirs == 0:
        return float("nan"), float("nan")
    df = (ours + theirs) ** 2 / (ours ** 2 / (len(x) - 1) + theirs ** 2 / (len(d) - 1))
    half = float(stats.t.ppf(0.5 + confidence / 2, df)) * np.sqrt(ours + theirs) * 100.0 / d.mean()
    return float(ratio - half), float(ratio + half)


# Against dense SAC, from where the CI lies: the outcomes, as the table words them and as a sentence does
ANSWERS = {"below": "below (the CI is under 100%)", "above": "above (the CI is over 100%)",
           "within": "not told apart (the CI holds 100%)",
           "none": f"no interval (under {CI_MIN_SEEDS} seeds, or no spread)"}
SENTENCES = {"below": "is below dense SAC", "above": "is above dense SAC", "within": "is not told apart from dense SAC",
             "none": "has no interval"}


def outcome(ci: Tuple[float, float]) -> str:
    """Which of ANSWERS a 95% CI of a % of dense SAC gives: under 100%, over it, holding it, or no interval."""
    low, high = ci
    if not (np.isfinite(low) and np.isfinite(high)):
        return "none"
    return "below" if high < 100.0 else "above" if low > 100.0 else "within"


def score_cis(cells: Dict[tuple, Cell]) -> Dict[tuple, Tuple[float, float]]:
    """score_ci for every cell with a dense SAC reference on its env ((NaN, NaN) for the others and dense SAC)."""
    dense = dense_cells(cells)
    return {key: score_ci(c, dense[c.env]) if c.method != DENSE and c.env in dense
            else (float("nan"), float("nan")) for key, c in cells.items()}


def score_matrices(cells: Dict[tuple, Cell]) -> Dict[Tuple[str, float, str], Tuple[tuple, np.ndarray]]:
    """(method, sparsity, variant) -> (envs, normalized scores as rliable wants them: fractions of dense
    SAC, runs x envs), over the envs where the method has runs, with as many seeds per env as the env
    with fewest (the lowest seeds)."""
    by_method = defaultdict(dict)
    for c in cells.values():
        if c.sparsity is not None and np.all(np.isfinite(c.scores)):  # (at equal data where a cell took more)
            by_method[(c.method, c.sparsity, c.variant)][c.env] = c.scores / 100.0
    out = {}
    for key, per_env in by_method.items():
        n = min(len(v) for v in per_env.values())
        out[key] = (tuple(sorted(per_env)), np.stack([per_env[env][:n] for env in sorted(per_env)], axis=1))
    return out


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's metrics.probability_of_improvement without its scipy call per env and resample (95% of a report's
    time): per env (column) the Mann-Whitney U of X over Y divided by the pairs, P(X > Y) + P(X = Y) / 2 over every
    run of X against every run of Y, then the mean over envs. x: runs x envs, y: runs x envs (tests check it
    equals rliable's)."""
    x, y = np.asarray(x)[:, None, :], np.asarray(y)[None, :, :]
    return float(np.mean(np.mean(x > y, axis=(0, 1)) + 0.5 * np.mean(x == y, axis=(0, 1))))


def seeded_interval_estimates(scores: dict, func, reps: int, seed: int):
    """rliable's get_interval_estimates, reproducible: its StratifiedBootstrap draws each resample with numpy's
    global np.random.choice, whatever random_state it is given (rliable 1.2.0), so the same report gave a CI of
    [0.17, 0.92] once and [0.17, 1.00] the next time. The global generator is seeded from --bootstrap-seed for the
    call and put back as it was after it."""
    from rliable import library as rly

    state = np.random.get_state()
    np.random.seed(seed)
    try:
        return rly.get_interval_estimates(scores, func, reps=reps, random_state=np.random.RandomState(seed))
    finally:
        np.random.set_state(state)


def scored_sparsity_over(cells: Dict[tuple, Cell], key: Tuple[str, float, str]) -> str:
    """The sparsity a (method, sparsity, variant)'s networks had where scored, the mean over its envs' cells."""
    found = [c.scored_sparsity for c in cells.values() if (c.method, c.sparsity, c.variant) == key]
    found = [v for v in found if np.isfinite(v).all()]
    return "-" if not found else " / ".join(f"{float(np.mean([v[i] for v in found])):.3f}" for i in (0, 1))


# How often rliable's 95% stratified-bootstrap CI held the true value on simulated 3-env studies (runs per env ->
# (IQM, P(X > Y))): `python tools/ci_coverage.py --aggregates --seeds 3 5 10 --trials 200 --reps 1000`, 2026-12-23
# (each figure within about +-2 points: 200 trials). Below 95%: the bootstrap of a few runs is too narrow.
AGGREGATE_COVERAGE = {3: (0.900, 0.910), 5: (0.920, 0.950), 10: (0.940, 0.935)}


def coverage_note(which: str) -> str:
    """The measured coverage of the aggregates' "95%" intervals, said beside them."""
    i = {"iqm": 0, "poi": 1}[which]
    held = ", ".join(f"{100 * c[i]:.0f}% at {n} runs per env" for n, c in AGGREGATE_COVERAGE.items())
    return (f"On simulated 3-env studies this \"95%\" interval held the true value {held} "
            "(tools/ci_coverage.py --aggregates; docs/implementation-notes.md).")


def aggregates(cells: Dict[tuple, Cell], reps: int, seed: int) -> Tuple[str, List[dict]]:
    """IQM with 95% stratified-bootstrap CIs per method and sparsity, and the probability of
    improvement of every PlaD variant over every other method at the same sparsity."""
    import warnings

    from rliable import metrics

    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)  # arch, via rliable
    with_envs = score_matrices(cells)
    if not with_envs:
        return "", []
    envs_of = {k: envs for k, (envs, _) in with_envs.items()}
    matrices = {k: m for k, (_, m) in with_envs.items()}
    names = {k: f"{k[0]}{' [' + k[2] + ']' if k[2] else ''} @ {k[1]:g}" for k in matrices}
    iqm, iqm_ci = seeded_interval_estimates({names[k]: v for k, v in matrices.items()},
                                            lambda x: np.array([metrics.aggregate_iqm(x)]), reps, seed)
    lines = ["### Aggregate over envs (rliable): IQM of normalized scores, 95% stratified-bootstrap CI\n",
             "Each cell's headline scores: at equal env data where the cell took more env data than dense SAC. "
             "aggregates.csv gives the IQM in the same unit (% of dense SAC), the probability of improvement as a "
             "probability. " + coverage_note("iqm") + "\n",
             "| method @ sparsity | sparsity scored (actor / critic, mean over envs) | envs | runs per env | "
             "IQM (% of dense) | 95% CI |", "|---|---|---|---|---|---|"]
    rows = []
    for k in sorted(matrices, key=lambda k: (k[1], method_rank(k[0]), k[2])):
        n = names[k]
        ci = (f"[{100 * iqm_ci[n][0][0]:.1f}, {100 * iqm_ci[n][1][0]:.1f}]" if matrices[k].shape[0] > 1
              else "n/a, 1 run per env")  # a bootstrap over one run per env is no interval
        lines.append(f"| {n} | {scored_sparsity_over(cells, k)} | {len(envs_of[k])} | {matrices[k].shape[0]} | "
                     f"{100 * iqm[n][0]:.1f} | {ci} |")
        rows.append({"kind": "iqm", "method": k[0], "sparsity": k[1], "variant": k[2], "unit": "% of dense SAC",
                     "value": 100 * iqm[n][0], "ci_low": 100 * iqm_ci[n][0][0], "ci_high": 100 * iqm_ci[n][1][0]})
    pairs = {}
    for a in matrices:
        for b in matrices:
            # the same envs; as many runs per env in both (the lowest seeds): rliable pairs the columns and
            # bootstraps both together, and arch wants as many rows in each (a sweep part-way through has more of one)
            if a[0].startswith("plad") and a != b and a[1] == b[1] and envs_of[a] == envs_of[b]:
                n = min(matrices[a].shape[0], matrices[b].shape[0])
                pairs[(a, b)] = (matrices[a][:n], matrices[b][:n])
    if pairs:
        labels = {p: f"{names[p[0]]} > {names[p[1]]}" for p in pairs}
        prob, prob_ci = seeded_interval_estimates({labels[p]: v for p, v in pairs.items()},
                                                  probability_of_improvement, reps, seed)
        lines += ["", "### Probability of improvement, P(X > Y), 95% stratified-bootstrap CI\n", coverage_note("poi") + "\n",
                  "| X > Y | envs | runs per env | P | 95% CI |", "|---|---|---|---|---|"]
        for p in sorted(pairs, key=lambda p: labels[p]):
            n = labels[p]
            value, (low, high) = float(np.ravel(prob[n])[0]), np.ravel(prob_ci[n])[:2].astype(float)
            ci = f"[{low:.2f}, {high:.2f}]" if pairs[p][0].shape[0] > 1 else "n/a, 1 run per env"
            lines.append(f"| {n} | {pairs[p][0].shape[1]} | {pairs[p][0].shape[0]} | {value:.2f} | {ci} |")
            rows.append({"kind": "probability_of_improvement", "method": f"{p[0][0]} > {p[1][0]}", "sparsity": p[0][1],
                         "variant": p[0][2], "unit": "probability", "value": value, "ci_low": low, "ci_high": high})
    return "\n".join(lines) + "\n", rows


def evaluations_scored(r: RunRecord, step: int) -> int:
    """How many evaluations of a run lie at or before the step it is scored at."""
    return int(np.sum(r.steps <= step))


def method_rank(method: str) -> tuple:
    """Methods in the order of sweep.METHODS (dense first, the paper's table order), others after."""
    known = list(METHODS)
    return (known.index(method) if method in known else len(known), method)


def dense_cells(cells: Dict[tuple, Cell]) -> Dict[str, Cell]:
    """Each env's dense SAC cell, the 100% of every % of dense SAC (make_cells refuses two on one env)."""
    return {c.env: c for c in cells.values() if c.method == DENSE}
