"""report.py's reading of runs: each run folder's args.json, done.json and TensorBoard events as a `RunRecord`,
its label (the method, and the flags that make it a variant), and the runs a sweep lists that have no folder.

TRY NOT TO MODIFY. A run is labelled by what its resolved arguments differ in from its method's defaults, so a
copied script's runs sit beside the original's under their own label.
"""

import functools
import json
import logging
import os
from collections import defaultdict
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np
import tyro

import plasticity as pl
from plad_utils.flags import fail
from sweep import METHODS, PAPER_SEEDS, read_status


PAPER_SEED_COUNT = len(PAPER_SEEDS)  # the paper's 5 independent seeds
EVAL_TAG = "eval/episodic_return"
EXTRA_TAG = "charts/extra_env_steps"  # env steps taken outside the step counter (cumulative)
SPARSITY_TAGS = ("sparsity/actor", "sparsity/critic", "sparsity/q_network")  # the sparsity of the networks, logged at every eval
FLOPS_TAG = "charts/train_flops"  # the training scripts' training FLOPs so far (their update_flops)
PLASTICITY_METRICS = (pl.dormant_tag(0.025), pl.dormant_tag(0.0), "srank", "effective_rank", "feature_norm",
                      "param_norm", "grad_norm", "grown")  # the report's plasticity section, in this order


# The training signals of Fig. 4 (critic loss, Q-value) and Fig. 24 (App. B.2's policy distance of the
# buffer's oldest data): name -> the tags averaged, per script (the first set a run logged all of): SAC's
# twin critics averaged, DQN's one Q-network. A run that logged none of a signal's sets has no such signal.
TRAINING_SIGNALS = {"critic_loss": (("losses/qf1_loss", "losses/qf2_loss"), ("losses/td_loss",)),
                    "q_value": (("losses/qf1_values", "losses/qf2_values"), ("losses/q_values",)),
                    "policy_distance": (("plasticity/policy_distance",),)}
SIGNAL_NAMES = {"critic_loss": "critic loss (TD error², batch mean)", "q_value": "Q-value (batch mean)",
                "policy_distance": "policy distance of the oldest 256 (App. B.2)"}
DENSE = "dense"
ORIGINAL_EXPERIMENTS = ("plad_sac_jax", "plad_dqn_jax")  # the scripts' default --exp-name; any other labels its runs
PAPER_ROW = {"plad-text": "plad", "plad-refill-10k": "plad"}  # every reading of PlaD sits beside the paper's one PlaD row


# Flags that never make two runs different experiments (seeds, bookkeeping, logging, output).
# A run written before one of these flags existed lacks it in its args.json, and is still the same experiment.
NOT_A_SETTING = {"seed", "exp_name", "run_name", "runs_dir", "resume", "eval_freq", "eval_episodes", "log_freq",
                 "progress_freq", "track_wsr_freq", "checkpoint_freq", "keep_checkpoints", "save_model",
                 "total_timesteps", "env_id", "prune_method", "target_sparsity", "capture_video", "video_freq",
                 "eval_model", "eval_epsilon", "track", "wandb_project_name", "wandb_entity"}


# The SAC settings every method shares with dense SAC: a run that differs from its env's dense runs in one is
# labelled with it (mark_variants), never silently scored against another network
SHARED_WITH_DENSE = ("hidden_dim", "activation", "gamma", "tau", "batch_size", "learning_starts", "policy_lr", "q_lr",
                     "autotune", "alpha", "target_entropy_scale")
FRACTIONS_OF_RUN = ("prune_start", "prune_end", "mask_update_end")  # their defaults scale with --total-timesteps
FRACTIONS_OF_REFERENCE_RUN = ("memory_reset_interval", "prune_freq")  # ... and these, in --plad-reading reference


@dataclass
class RunRecord:
    path: str
    env: str
    method: str
    sparsity: Optional[float]
    seed: int
    total_timesteps: int
    finished: bool
    steps: np.ndarray  # evaluation steps
    returns: np.ndarray  # eval/episodic_return at those steps
    args: dict
    scalars: Dict[str, Tuple[np.ndarray, np.ndarray]]  # read_scalars
    variant: str = ""


def read_scalars(run_dir: str) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
    """(steps, values) of every scalar the report uses (the evaluations, the uncounted env steps, the
    training FLOPs, the plasticity metrics, the training signals of Figs. 4 and 24), through TensorBoard's
    own reader (which drops the events a resumed run purged, as TensorBoard does); a tag the run never
    logged is absent."""
    from tensorboard.backend.event_processing import event_accumulator

    acc = event_accumulator.EventAccumulator(run_dir, size_guidance={event_accumulator.SCALARS: 0})
    tb_log = logging.getLogger("tensorboard")
    level = tb_log.level
    tb_log.setLevel(logging.ERROR)  # (its reader warns of "a TensorFlow restart" at each resumed run's purge: the run
    try:  # wrote that purge on resuming, it is no fault; a newcomer read the warning as one)
        acc.Reload()
    finally:
        tb_log.setLevel(level)
    out = {}
    signal_tags = {tag for sets in TRAINING_SIGNALS.values() for tags in sets for tag in tags}
    for tag in acc.Tags()["scalars"]:
        if tag in (EVAL_TAG, EXTRA_TAG, FLOPS_TAG) or tag in signal_tags or plasticity_metric(tag) or tag in SPARSITY_TAGS:
            events = acc.Scalars(tag)
            out[tag] = (np.array([e.step for e in events], dtype=np.int64), np.array([e.value for e in events], dtype=np.float64))
    return out


def plasticity_metric(tag: str) -> Optional[Tuple[str, str]]:
    """(metric, network) of a network-level plasticity scalar the report tabulates, else None."""
    parsed = pl.split_plasticity_tag(tag)
    if parsed is None or parsed[2] or parsed[0] not in PLASTICITY_METRICS:
        return None
    return parsed[0], parsed[1]


def training_signal(r: "RunRecord", name: str) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """(steps, values) of one of the training signals (TRAINING_SIGNALS): the mean of its tags at the steps they
    all logged; None if the run logged none of its tag sets."""
    for tags in TRAINING_SIGNALS[name]:
        if all(tag in r.scalars for tag in tags):
            steps = functools.reduce(np.intersect1d, [r.scalars[tag][0] for tag in tags])
            values = [r.scalars[tag][1][np.searchsorted(r.scalars[tag][0], steps)] for tag in tags]
            return steps, np.mean(values, axis=0)
    return None


def value_at(series: Tuple[np.ndarray, np.ndarray], step: int, default: float = 0.0) -> float:
    """The last value of a (steps, values) series logged at or before `step`."""
    steps, values = series
    i = np.searchsorted(steps, step, side="right")
    return float(values[i - 1]) if i else default


def env_steps_taken(r: "RunRecord", step: int) -> int:
    """The env steps a run had taken by counted step `step`: the counter plus the steps taken outside it
    (the reference reading's refills after each memory reset, charts/extra_env_steps)."""
    return int(step + value_at(r.scalars.get(EXTRA_TAG, (np.zeros(0), np.zeros(0))), step))


def train_flops(r: "RunRecord", step: int) -> float:
    """The training FLOPs a run had spent by counted step `step` (NaN where it did not log them: a run from
    before the count)."""
    return value_at(r.scalars[FLOPS_TAG], step) if FLOPS_TAG in r.scalars else float("nan")


# --- What a run ran: its label from its resolved arguments -------------------------------------------------
# A run's label is what it ran, read from its args.json, never guessed: the sweep method (sweep.METHODS) whose
# flags, resolved by the script for the run's env, length and sparsity, give exactly the run's settings; else its
# method and reading plus the flags in which the run differs from them ("plad (--buffer-size 10000
# --no-memory-reset)"). A sweep.json is not read for it: the same runs get the same labels without one.
SCRIPT_MODULES = {"plad_sac_jax.py": "plad_sac_jax", "plad_dqn_jax.py": "plad_dqn_jax"}
NOT_COMPARED = NOT_A_SETTING - {"prune_method"}  # (env, length and sparsity are the run's own in what it is compared to)


def script_of(args: dict) -> str:
    return "plad_dqn_jax.py" if "target_network_frequency" in args else "plad_sac_jax.py"  # (a DQN-only Args field)


@functools.lru_cache(maxsize=None)
def resolved_settings(script: str, flags: Tuple[str, ...], run: Tuple[Tuple[str, str], ...]) -> Optional[dict]:
    """The settings the original `script` resolves `flags` to, given the run's own env, length, sparsity and SAC
    settings (`run`: (field, JSON value) pairs); None where it refuses them (e.g. an env this machine lacks)."""
    import contextlib
    import dataclasses
    import importlib
    import io

    module = importlib.import_module(SCRIPT_MODULES[script])
    fields = {f.name for f in dataclasses.fields(module.Args)}
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            given = tyro.cli(module.Args, args=list(flags))
            given = dataclasses.replace(given, **{k: json.loads(v) for k, v in run if k in fields})
            return dataclasses.asdict(module.resolve_args(given))
    except (SystemExit, Exception):  # noqa: BLE001 - a run this version cannot resolve is labelled by its own flags
        return None


def differing_flags(args: dict, settings: dict) -> List[str]:
    """The settings in which a run differs from `settings`, as the flags that give them (keys the run's args.json
    lacks, from before a flag existed, and keys this version has no more are not compared)."""
    out = []
    for key in sorted(k for k in settings if k in args and k not in NOT_COMPARED):
        value = args[key]
        if json.dumps(value) == json.dumps(settings[key]):
            continue
        flag = "--" + key.replace("_", "-")
        out.append((flag if value else "--no-" + flag[2:]) if isinstance(value, bool) else f"{flag} {value}")
    return out


def run_label(args: dict) -> str:
    """What a run ran (see above): a sweep method's name, or its method and reading plus its other flags."""
    script, method = script_of(args), args["prune_method"]
    run = [("env_id", args["env_id"]), ("total_timesteps", args["total_timesteps"])]
    run += [] if method == "dense" else [("target_sparsity", args["target_sparsity"])]
    run += [(k, args[k]) for k in SHARED_WITH_DENSE if k in args]  # (told apart from dense SAC's by mark_variants)
    run = tuple((k, json.dumps(v)) for k, v in run)
    own = lambda flags: resolved_settings(script, tuple(flags), run)  # noqa: E731
    candidates = [(name, spec.flags) for name, spec in METHODS.items() if spec.script == script
                  and spec.flags[spec.flags.index("--prune-method") + 1] == method]
    for name, flags in candidates:  # (in the tables' order: at 1M plad and plad-refill-10k are one run, plad)
        settings = own(flags)
        if settings is not None and not differing_flags(args, settings):
            return name
    base = ["--prune-method", method] + (["--plad-reading", args["plad_reading"]] if "plad_reading" in args else [])
    settings = own(base)
    if settings is None:
        return method
    name = next((n for n, flags in candidates if own(flags) == settings), None)
    name = name or " ".join([method] + base[2:])
    extra = differing_flags(args, settings)
    return f"{name} ({' '.join(extra)})" if extra else name


def rlx2_3m(records: List["RunRecord"]):
    """RLx2 (3M) is RLx2 run three times as long as the other methods (the paper's 3M of 1M): an rlx2 run of 3M
    steps, or of three times its env's dense SAC runs' steps, is labelled rlx2-3m."""
    dense_steps = defaultdict(set)
    for r in records:
        if r.args["prune_method"] == "dense":
            dense_steps[r.env].add(r.total_timesteps)
    for r in records:
        prefix, _, method = r.method.rpartition("/")
        if method == "rlx2" and (r.total_timesteps == 3_000_000 or r.total_timesteps in {3 * t for t in dense_steps[r.env]}):
            r.method = f"{prefix}/rlx2-3m" if prefix else "rlx2-3m"


def find_run_dirs(folders: Tuple[str, ...]) -> List[str]:
    """The run folders (with an args.json) under `folders`. Links to folders are followed (a folder of
    links to the runs of several sweeps is read as they are), each real folder once: a run reached
    twice counts once, and a link back up does not loop."""
    found, seen = [], set()
    for folder in folders:
        if not os.path.isdir(folder):
            fail(f"{folder!r} is not a folder")
        for root, dirs, files in os.walk(folder, followlinks=True):
            if os.path.realpath(root) in seen:
                dirs[:] = []
                continue
            seen.add(os.path.realpath(root))
            dirs[:] = sorted(d for d in dirs if ".incomplete-" not in d and d not in ("checkpoints", "report"))
            if "args.json" in files:
                found.append(root)
                dirs[:] = []
    return found


def read_json(path: str, default=None):
    """A JSON object from a run folder, or ValueError (one line) if it is not one."""
    if default is not None and not os.path.isfile(path):
        return default
    try:
        with open(path) as f:
            value = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"{os.path.basename(path)} cannot be read ({type(e).__name__})")
    if not isinstance(value, dict):
        raise ValueError(f"{os.path.basename(path)} is not a JSON object")
    return value


def load_runs(folders: Tuple[str, ...], unreadable: Optional[list] = None) -> List[RunRecord]:
    """The run folders under `folders`; one that cannot be read goes to `unreadable` as (path, why)."""
    records = []
    for run_dir in find_run_dirs(folders):
        try:
            args, done = read_json(os.path.join(run_dir, "args.json")), read_json(os.path.join(run_dir, "done.json"), {})
            for key, kinds in (("env_id", str), ("prune_method", str), ("seed", int), ("total_timesteps", int),
                               ("target_sparsity", (int, float))):
                if key not in args:
                    raise ValueError(f"args.json has no {key!r}")
                if not isinstance(args[key], kinds) or isinstance(args[key], bool):  # (an args.json edited by hand)
                    raise ValueError(f"args.json's {key!r} is {args[key]!r}, not a value a run writes")
        except ValueError as e:
            if unreadable is None:
                raise
            unreadable.append((run_dir, str(e)))
            continue
        try:
            scalars = read_scalars(run_dir)
        except OSError as e:  # (an events file that cannot be read: permissions)
            if unreadable is None:
                fail(f"{run_dir}: its events cannot be read ({e.strerror or e})")
            unreadable.append((run_dir, f"its events cannot be read ({e.strerror or e})"))
            continue
        method = run_label(args)
        sparsity = None if args["prune_method"] == DENSE else float(args["target_sparsity"])
        if args.get("exp_name", ORIGINAL_EXPERIMENTS[0]) not in ORIGINAL_EXPERIMENTS:  # a copied script, or --exp-name
            method = f"{args['exp_name']}/{method}"  # (its rows beside the original's, never pooled with them)
        steps, returns = scalars.get(EVAL_TAG, (np.zeros(0, dtype=np.int64), np.zeros(0)))
        records.append(RunRecord(run_dir, args["env_id"], method, sparsity, int(args["seed"]), int(args["total_timesteps"]),
                                 done.get("total_timesteps", -1) >= args["total_timesteps"], steps, returns, args, scalars))
    rlx2_3m(records)
    return records


def mark_variants(records: List[RunRecord]):
    """Runs of one method and sparsity (over all envs) whose other settings differ get those settings
    as a variant label (e.g. "dwr_gain=none"), so that they are never averaged together; and a run whose
    SAC settings (SHARED_WITH_DENSE) differ from its env's dense SAC runs is labelled with them
    ("hidden_dim=1, dense: 256"): its % of dense SAC compares two networks, and says so."""
    groups = defaultdict(list)
    for r in records:
        groups[(r.method, r.sparsity)].append(r)
    for group in groups.values():
        settings = [setting_values(r.args) for r in group]
        keys = sorted({k for s in settings for k in s})
        differing = [k for k in keys if len({json.dumps(s.get(k)) for s in settings}) > 1]
        for r, s in zip(group, settings):
            r.variant = " ".join(f"{k}={s.get(k)}" for k in differing)
    dense = defaultdict(dict)  # env -> shared setting -> the dense runs' values
    for r in records:
        if r.method == DENSE:
            for k in SHARED_WITH_DENSE:
                dense[r.env].setdefault(k, set()).add(json.dumps(r.args.get(k)))
    for r in records:
        if r.method == DENSE or r.env not in dense:
            continue
        apart = [k for k in SHARED_WITH_DENSE if dense[r.env].get(k) and json.dumps(r.args.get(k)) not in dense[r.env][k]]
        label = " ".join(f"{k}={r.args.get(k)} (dense: {'/'.join(sorted(dense[r.env][k]))})"
                         for k in apart if f"{k}=" not in r.variant)
        r.variant = " ".join(x for x in (r.variant, label) if x)


def setting_values(args: dict) -> dict:
    """A run's settings that make it a different experiment; schedule points that default to
    fractions of the run are compared as fractions, so runs of other lengths are the same setting
    (and a cell that mixes lengths is refused, not split)."""
    out = {"plad_reading": "text", **{k: v for k, v in args.items() if k not in NOT_A_SETTING}}
    for k in FRACTIONS_OF_RUN + (FRACTIONS_OF_REFERENCE_RUN if out["plad_reading"] == "reference" else ()):
        if out.get(k) is not None:
            out[k] = f"{out[k] / args['total_timesteps']:g} of the run"
    return out


def missing_from_sweeps(folders: Tuple[str, ...], records: List[RunRecord]) -> List[str]:
    """Runs a sweep.json lists that have no run folder, or that it marks failed."""
    have = {os.path.basename(r.path) for r in records}
    out = []
    for folder in folders:
        for name, s in read_status(folder).items():
            if s["status"] == "failed":
                out.append(f"{name}: failed (exit {s.get('returncode')}; {s.get('log')})")
            elif name not in have:
                out.append(f"{name}: no run folder yet (sweep status {s['status']})")
    return out
