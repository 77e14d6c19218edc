"""Env steps per second of DQN with training on (an update every 4 steps): dense DQN, PlaD at 0.9
and, with --vs-cleanrl, CleanRL's `dqn_atari_jax.py`, in interleaved rounds on one core; and the
replay memory's bytes per transition at 1M.

Every script is measured the same way: two runs in a subprocess that differ only in length, both past
--learning-starts, timed whole. Their difference is --learning-steps of the learning phase; imports,
compilation, the env's start and the random phase cancel. PlaD's masks are at 0.9 before learning
starts and its memory reset is past the end (a reset would pause updates and inflate the figure).

    taskset -c 1 python benchmarks/dqn_sps.py [--rounds 3] [--learning-steps 3000]

CleanRL's script is the peer a user would otherwise run (the paper's DQN is built on it). It is not
part of this project. Fetch it and give it its own virtual environment (it needs torch for its
replay buffer, gymnasium 0.29 for its wrappers' names; the same JAX as this project, so that the
ratio compares the two scripts and not two XLA versions):

    git clone https://github.com/vwxyzjn/cleanrl ../cleanrl
    python -m venv .cleanrl && .cleanrl/bin/pip install torch==2.13.0 gymnasium==0.29.1 ale-py==0.9.0 \\
        jax==0.10.2 jaxlib==0.10.2 flax==0.12.8 optax==0.2.9 tyro tensorboard opencv-python-headless
    taskset -c 1 python benchmarks/dqn_sps.py --vs-cleanrl --cleanrl-dir ../cleanrl --cleanrl-python .cleanrl/bin/python

(torch's CPU build is enough: add `--extra-index-url https://download.pytorch.org/whl/cpu` where
PyPI would give a CUDA build.)
"""

import dataclasses
import os
import re
import statistics
import subprocess
import sys
import tempfile
import typing

import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from plad_utils.buffers import FrameReplayMemory  # noqa: E402
from plad_utils.machine import cpu_model  # noqa: E402

# Runs a training script as `python script.py ...` would, and prints its wall time. ale-py 0.9 and
# newer register the Atari ids with gymnasium when imported; CleanRL's script does not import it.
TIMED_RUN = """
import os, runpy, sys, time
import ale_py
script = sys.argv[1]
sys.argv = [script] + sys.argv[2:]
sys.path.insert(0, os.path.dirname(os.path.abspath(script)))
t0 = time.perf_counter()
runpy.run_path(script, run_name="__main__")
print("seconds", time.perf_counter() - t0)
"""

# What the two scripts compute differently per step, printed beside the ratio.
DIFFERENCES = """\
  What differs per step (both: the Nature CNN, batch 32, Adam 1e-4, MSE TD loss, target copy every 1000):
  - the env: CleanRL resizes and greys the RGB frame with gymnasium 0.29's wrappers and stacks LazyFrames;
    here gymnasium's AtariPreprocessing takes ALE's grey frame and FrameStackObservation stacks it.
  - the replay memory: CleanRL's (SB3's, optimize_memory_usage) stores each stacked observation (28 KB a
    transition) and samples torch tensors; here one 84x84 frame a transition, stacked when sampled.
  - the update: here it also returns the acting weights (masked, DWR-scaled for PlaD), and every --log-freq
    (1000) steps the loop runs the plasticity diagnostics and its checks; CleanRL logs the loss every 100.
  - acting: both run the batch-1 greedy forward for the non-random actions (epsilon 0.01 once learning starts)."""


@dataclasses.dataclass
class Bench:
    env_id: str = "BreakoutNoFrameskip-v4"
    """Atari env of the measured runs"""
    rounds: int = 3
    """interleaved rounds (each measures dense, PlaD and, with --vs-cleanrl, CleanRL's script once)"""
    learning_steps: int = 3000
    """env steps of the learning phase that the two runs of a measurement differ by"""
    learning_starts: int = 1000
    """random steps before learning starts, in every run"""
    buffer_size: int = 100_000
    """replay capacity of every run (CleanRL's memory holds 28 KB a transition: 2.8 GB at 100k)"""
    vs_cleanrl: bool = False
    """also time CleanRL's dqn_atari_jax.py (learning-phase SPS), interleaved with the rounds"""
    cleanrl_dir: str = "../cleanrl"
    """--vs-cleanrl: a checkout of github.com/vwxyzjn/cleanrl (its cleanrl/dqn_atari_jax.py and cleanrl_utils/)"""
    cleanrl_python: str = sys.executable
    """--vs-cleanrl: the Python of CleanRL's virtual environment (torch, gymnasium 0.29)"""


def command(method: str, bench: Bench, total: int, runs_dir: str) -> typing.Tuple[str, list]:
    """(python, arguments) of one run of `method` with `total` env steps."""
    common = ["--env-id", bench.env_id, "--total-timesteps", str(total), "--learning-starts", str(bench.learning_starts),
              "--buffer-size", str(bench.buffer_size)]
    if method == "cleanrl":
        return bench.cleanrl_python, [os.path.join(bench.cleanrl_dir, "cleanrl", "dqn_atari_jax.py"), *common]
    ours = [os.path.join(ROOT, "plad_dqn_jax.py"), *common, "--runs-dir", runs_dir, "--progress-freq", str(total)]
    if method == "dense":
        return sys.executable, [*ours, "--prune-method", "dense"]
    # PlaD: at 0.9 before learning starts, no memory reset inside the run
    return sys.executable, [*ours, "--prune-method", "plad", "--target-sparsity", "0.9", "--prune-start", "1",
                            "--prune-end", str(bench.learning_starts), "--prune-freq", "250",
                            "--memory-reset-interval", str(10 * total), "--collection-after-reset", str(total)]


def timed(method: str, bench: Bench, total: int) -> typing.Optional[float]:
    """Wall seconds of one run, or None (with the reason printed) if it failed."""
    with tempfile.TemporaryDirectory() as tmp:
        python, argv = command(method, bench, total, os.path.join(tmp, "runs"))
        env = dict(os.environ)  # (JAX picks its platform as the user's environment says: a GPU where there is one)
        if method == "cleanrl":
            env["PYTHONPATH"] = os.path.abspath(bench.cleanrl_dir)  # its cleanrl_utils
        done = subprocess.run([python, "-c", TIMED_RUN, *argv], capture_output=True, text=True, env=env, cwd=tmp)
    found = re.search(r"^seconds (\S+)$", done.stdout, re.M)
    if done.returncode != 0 or not found:
        print(f"{method} could not run ({python}): {(done.stderr.strip().splitlines() or ['no output'])[-1]}", flush=True)
        return None
    return float(found.group(1))


def learning_sps(method: str, bench: Bench) -> typing.Optional[float]:
    """Learning-phase env steps per second: the difference of a short and a long run."""
    short = bench.learning_starts + 1000
    seconds = [timed(method, bench, steps) for steps in (short, short + bench.learning_steps)]
    return None if None in seconds else bench.learning_steps / (seconds[1] - seconds[0])


def main(bench: Bench):
    if bench.learning_steps < 1000 or bench.rounds < 1:
        raise SystemExit(f"error: --learning-steps must be >= 1000 and --rounds >= 1, got {bench.learning_steps}, {bench.rounds}")
    if bench.vs_cleanrl and not os.path.isfile(os.path.join(bench.cleanrl_dir, "cleanrl", "dqn_atari_jax.py")):
        raise SystemExit(f"error: --cleanrl-dir: no cleanrl/dqn_atari_jax.py in {bench.cleanrl_dir!r} "
                         "(git clone https://github.com/vwxyzjn/cleanrl there)")
    model = cpu_model()
    print(f"machine: {model}; cores this process may use: {len(os.sched_getaffinity(0))}", flush=True)
    memory = FrameReplayMemory(1_000_000)  # numpy allocates lazily: nothing is touched here
    print(f"replay memory at 1M transitions: {memory.nbytes / 1e9:.2f} GB, "
          f"{memory.nbytes / memory.capacity:.0f} bytes per transition (a naive obs + next_obs buffer: "
          f"{2 * 4 * 84 * 84} bytes)", flush=True)
    methods = ["dense", "plad"] + (["cleanrl"] if bench.vs_cleanrl else [])
    results = {m: [] for m in methods}
    for r in range(bench.rounds):
        for m in list(results):
            sps = learning_sps(m, bench)
            if sps is None:
                print(f"  carrying on without {m}", flush=True)
                del results[m]
                continue
            results[m].append(sps)
            print(f"round {r + 1} {m:>7}: learning-phase {sps:6.1f} env steps/s", flush=True)
    med = {m: statistics.median(v) for m, v in results.items()}
    print(f"\n{bench.env_id}, batch 32, an update every 4 steps, buffer {bench.buffer_size}, {bench.rounds} interleaved "
          f"rounds of {bench.learning_steps} learning steps (medians [range]):")
    for m, v in results.items():
        print(f"  {m:>7}: {med[m]:6.1f} SPS [{min(v):.1f}-{max(v):.1f}]")
    def ratios(a: str, b: str, unit: str) -> str:  # of the medians, then round by round (the rounds are interleaved)
        per_round = [x / y for x, y in zip(results[a], results[b])]
        show = (lambda r: f"{r:.1%}") if unit == "%" else (lambda r: f"{r:.2f}x")
        return f"{show(med[a] / med[b])} of the medians; per round {', '.join(map(show, per_round))} " \
               f"(median {show(statistics.median(per_round))})"
    if "dense" in med and "plad" in med:
        print(f"  PlaD (0.9, DWR) / dense: {ratios('plad', 'dense', '%')}")
    if "cleanrl" in med:
        for m in ("dense", "plad"):
            if m in med:
                print(f"  {m} / CleanRL's dqn_atari_jax.py: {ratios(m, 'cleanrl', 'x')}")
        print(DIFFERENCES)


if __name__ == "__main__":
    main(tyro.cli(Bench))
