"""Steps per second of SAC's learning phase: dense vs the sparse methods at 0.9, on Hopper-v4.

Two figures per method, measured interleaved in one process (this machine's speed drifts):
- `update/s`: the jitted update alone on batches from a filled buffer, the ceiling that
  "one fused update per step" sets;
- `loop SPS`: the whole training loop of plad_sac_jax.py (env step, acting, buffer, update,
  logging, and each method's own extras: SET/RigL topology updates every 1000 steps, RLx2's
  3-step targets), its charts/SPS windows after learning starts and after pruning has reached
  0.9, evaluation excluded. PlaD's memory reset would stop updates for 5k steps (inflating SPS),
  so the reset interval is set past the end of the measured run.

    python benchmarks/sac_sps.py [--rounds 2] [--learning-steps 3000]
    python benchmarks/sac_sps.py --methods dense plad magnitude static set rigl rlx2 --rounds 1
    python benchmarks/sac_sps.py --methods dense plad plad-text   # the two readings of PlaD
"""

import dataclasses
import os
import statistics
import sys
import tempfile
import time
import typing

import gymnasium as gym
import jax
import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common_prune as cp  # noqa: E402
import plad_sac_jax as sac  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402


@dataclasses.dataclass
class Bench:
    env_id: str = "Hopper-v4"
    """MuJoCo env of the measured runs"""
    methods: tuple[str, ...] = ("dense", "plad")
    """methods to compare (ratios are to the first): a --prune-method of plad_sac_jax.py (plad in its default, the
    reference reading), or plad-text (PlaD in the text's reading); sparse ones at 0.9 with their defaults"""
    rounds: int = 2
    """rounds of the loop measurement (each measures every method once, in turn)"""
    learning_steps: int = 3000
    """env steps with updates per loop measurement (>= 1500; the first 1000 are not timed)"""
    update_iters: int = 300
    """timed jitted updates per method and round, in 5 alternating blocks"""


BENCH_METHODS = typing.get_args(sac.PruneMethod) + ("plad-text",)


def method_args(method: str, env_id: str, total: int, learning_starts: int) -> sac.Args:
    reading = dict(plad_reading="text") if method == "plad-text" else {}
    method = "plad" if method == "plad-text" else method
    common = dict(env_id=env_id, total_timesteps=total, learning_starts=learning_starts, eval_freq=0,
                  track_wsr_freq=0, log_freq=500, progress_freq=total)
    if method == "dense":
        return sac.Args(prune_method="dense", **common)
    if method in sac.SPARSE_TO_SPARSE:  # sparse from the start; RLx2 with its 3-step target from the first update
        return sac.Args(prune_method=method, target_sparsity=0.9, **common,
                        **(dict(nstep_delay=0) if method == "rlx2" else {}))
    # dense-to-sparse: at 0.9 before the first update (so on the env-step clock, in either reading);
    # PlaD's memory reset interval past the run's end
    return sac.Args(prune_method=method, target_sparsity=0.9, prune_start=1, prune_end=learning_starts,
                    prune_freq=max(1, learning_starts // 4), schedule_clock="env", memory_reset_interval=10 * total,
                    **reading, **common)


def update_timer(args: sac.Args):
    """A function that times `iters` jitted updates of one configured agent (built, filled and
    compiled once), on batches from a filled buffer; returns updates per second."""
    args = sac.resolve_args(args)
    env = gym.make(args.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = sac.make_sac(args, obs_dim, act_dim, np.ones(act_dim), np.zeros(act_dim))
    state, masks = agent.state, agent.masks
    if args.prune_method in sac.DENSE_TO_SPARSE:
        counts = sac.PerNetwork(*(cp.target_counts(d, m, args.prune_end, args.prune_start, args.prune_end)
                             for d, m in zip(agent.target_density, masks)))
        state, masks = agent.prune(state, masks, counts, jax.random.PRNGKey(0))
    rb = sac.ReplayBuffer(10_000, obs_dim, act_dim, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(10_000):
        rb.add(rng.standard_normal(obs_dim), rng.uniform(-1, 1, act_dim), rng.standard_normal(),
               rng.standard_normal(obs_dim), False, False, np.zeros(act_dim))
    for _ in range(20):  # compile and warm up
        state, acting, info = agent.update(state, masks, rb.sample(args.batch_size, args.nstep))
    acting["params"]["fc1"]["kernel"].block_until_ready()
    carry = [state]

    def timed(iters: int) -> float:
        state = carry[0]
        t0 = time.perf_counter()
        for _ in range(iters):
            state, acting, info = agent.update(state, masks, rb.sample(args.batch_size, args.nstep))
        acting["params"]["fc1"]["kernel"].block_until_ready()
        carry[0] = state
        return iters / (time.perf_counter() - t0)

    return timed


def loop_sps(args: sac.Args) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = sac.main(dataclasses.replace(args, runs_dir=tmp))
        ea = EventAccumulator(run_dir, size_guidance={"scalars": 0})
        ea.Reload()
        # windows fully inside the learning phase, skipping the first one (compilation)
        windows = [e.value for e in ea.Scalars("charts/SPS") if e.step > args.learning_starts + 1000]
    return statistics.median(windows)


def main(bench: Bench):
    if bench.learning_steps < 1500:  # the first 1000 learning steps (compilation) are not measured
        raise SystemExit(f"error: --learning-steps must be >= 1500, got {bench.learning_steps}")
    unknown = [m for m in bench.methods if m not in BENCH_METHODS]
    if unknown:
        raise SystemExit(f"error: --methods: unknown {', '.join(unknown)}; allowed: {', '.join(BENCH_METHODS)}")
    learning_starts = 1000
    total = learning_starts + bench.learning_steps
    methods = tuple(dict.fromkeys(bench.methods))
    results = {m: {"update/s": [], "loop SPS": []} for m in methods}
    # update-only: both agents built once, then short blocks alternated many times (drift-proof)
    timers = {m: update_timer(method_args(m, bench.env_id, total, learning_starts)) for m in methods}
    block = max(1, bench.update_iters // 5)
    for _ in range(5 * bench.rounds):
        for m in methods:
            results[m]["update/s"].append(timers[m](block))
    for r in range(bench.rounds):
        for m in methods:
            results[m]["loop SPS"].append(loop_sps(method_args(m, bench.env_id, total, learning_starts)))
            print(f"round {r + 1} {m:>9}: loop SPS {results[m]['loop SPS'][-1]:6.1f}", flush=True)
    print(f"\n{bench.env_id}, batch 256, 256x256 actor and twin critics, interleaved (medians; update-only over "
          f"{5 * bench.rounds} alternating blocks of {block} updates, loop over {bench.rounds} rounds):")
    for m in methods:
        u, s = (statistics.median(results[m][k]) for k in ("update/s", "loop SPS"))
        print(f"  {m:>9}: update-only {u:6.1f} updates/s ({1e3 / u:5.2f} ms)   training loop {s:6.1f} SPS   "
              f"loop/update {s / u:5.1%}")
    base = methods[0]
    for m in methods[1:]:
        ratios = (statistics.median(results[m][k]) / statistics.median(results[base][k]) for k in ("update/s", "loop SPS"))
        print(f"  {m} / {base}: update-only {next(ratios):.1%}, training loop {next(ratios):.1%}")


if __name__ == "__main__":
    main(tyro.cli(Bench))
