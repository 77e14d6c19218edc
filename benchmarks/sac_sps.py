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
    python benchmarks/sac_sps.py --methods dense plad dense-layernorm --vs-sbx   # sbx's SAC interleaved (below)

Besides, per method: the update's FLOPs and its kernel count (XLA's cost analysis and the compiled
HLO's entry computation: fusions, dots, copies), and the FLOP floor measured in the same run: the
update's FLOPs at the rate of a timed fp32 matmul of the update's largest shape (batch x hidden x
hidden, chained so that dispatch is amortized).

--vs-sbx: sbx's SAC (the SB3-style JAX SAC people use instead) on the same env and network (256x256,
batch 256, buffer 1M, one gradient step per env step), its learning-phase SPS between a short and a
longer run, in a subprocess of the Python given by --sbx-python (sbx is a benchmark-only install,
kept out of requirements.txt):

    python -m venv .sbx && .sbx/bin/pip install sbx-rl "gymnasium[mujoco]==1.4.0"
    python benchmarks/sac_sps.py --vs-sbx --sbx-python .sbx/bin/python

If it cannot run, the benchmark says so and carries on.
"""

import dataclasses
import os
import re
import statistics
import subprocess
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
from plad_utils.machine import cpu_model  # noqa: E402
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
    vs_sbx: bool = False
    """also time sbx's SAC (learning-phase SPS), interleaved with the loop rounds"""
    sbx_python: str = sys.executable
    """--vs-sbx: the Python that has sbx installed (a separate virtual environment)"""


BENCH_METHODS = typing.get_args(sac.PruneMethod) + ("plad-text", "dense-layernorm")


def method_args(method: str, env_id: str, total: int, learning_starts: int) -> sac.Args:
    reading = dict(plad_reading="text") if method == "plad-text" else {}
    method = "plad" if method == "plad-text" else method
    common = dict(env_id=env_id, total_timesteps=total, learning_starts=learning_starts, eval_freq=0,
                  track_wsr_freq=0, log_freq=500, progress_freq=total)
    if method == "dense":
        return sac.Args(prune_method="dense", **common)
    if method == "dense-layernorm":  # the control: dense SAC with the reference reading's LayerNorms
        return sac.Args(prune_method="dense", dwr=True, dwr_form="layernorm", **common)
    if method in sac.SPARSE_TO_SPARSE:  # sparse from the start; RLx2 with its 3-step target from the first update
        return sac.Args(prune_method=method, target_sparsity=0.9, **common,
                        **(dict(nstep_delay=0) if method == "rlx2" else {}))
    # dense-to-sparse: at 0.9 before the first update (so on the env-step clock, in either reading);
    # PlaD's memory reset interval past the run's end (magnitude and random have no reset)
    return sac.Args(prune_method=method, target_sparsity=0.9, prune_start=1, prune_end=learning_starts,
                    prune_freq=max(1, learning_starts // 4), schedule_clock="env",
                    **(dict(memory_reset_interval=10 * total) if method == "plad" else {}), **reading, **common)


def pruned_agent_and_buffer(args: sac.Args):
    """(resolved args, agent, state, masks, buffer): one configured agent, a dense-to-sparse one pruned to
    its target sparsity, and a buffer of 10k random transitions of the env's sizes (update-only timing)."""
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
    return args, agent, state, masks, rb


def update_timer(args: sac.Args):
    """A function that times `iters` jitted updates of one configured agent (built, filled and
    compiled once), on batches from a filled buffer; returns updates per second."""
    args, agent, state, masks, rb = pruned_agent_and_buffer(args)
    for _ in range(20):  # compile and warm up
        state, acting, info = agent.update(state, masks, rb.sample(args.batch_size, args.nstep))
    acting["params"]["fc1"]["kernel"].block_until_ready()
    carry = [state]
    compiled = agent.update.lower(state, masks, rb.sample(args.batch_size, args.nstep)).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    entry = compiled.as_text().split("ENTRY", 1)[1]
    kernels = {op: len(re.findall(rf"= \S+ {op}\(", entry)) for op in ("fusion", "dot", "copy")}

    def timed(iters: int) -> float:
        state = carry[0]
        t0 = time.perf_counter()
        for _ in range(iters):
            state, acting, info = agent.update(state, masks, rb.sample(args.batch_size, args.nstep))
        acting["params"]["fc1"]["kernel"].block_until_ready()
        carry[0] = state
        return iters / (time.perf_counter() - t0)

    timed.flops, timed.kernels = float(cost["flops"]), kernels
    return timed


def matmul_gflops(batch: int, hidden: int, rounds: int = 5) -> float:
    """fp32 GFLOP/s of this machine on the update's largest matmul shape, (batch, hidden) @ (hidden, hidden),
    50 chained in one jitted call (so dispatch is amortized); the best of `rounds`."""
    w = jax.random.normal(jax.random.PRNGKey(0), (hidden, hidden)) / hidden ** 0.5
    x = jax.random.normal(jax.random.PRNGKey(1), (batch, hidden))
    chain = jax.jit(lambda x, w: jax.lax.fori_loop(0, 50, lambda i, y: y @ w, x))
    chain(x, w).block_until_ready()
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(10):
            out = chain(x, w)
        out.block_until_ready()
        best = min(best, (time.perf_counter() - t0) / 500)
    return 2 * batch * hidden * hidden / best / 1e9


SBX_RUN = """
import sys, time, gymnasium as gym
from sbx import SAC
steps, starts = int(sys.argv[1]), int(sys.argv[2])
model = SAC("MlpPolicy", gym.make(sys.argv[3]), learning_starts=starts, batch_size=256, buffer_size=1_000_000,
            policy_kwargs=dict(net_arch=[256, 256]), seed=0, verbose=0)
t0 = time.perf_counter()
model.learn(total_timesteps=steps)
print("seconds", time.perf_counter() - t0)
"""


def sbx_sps(bench: "Bench", learning_starts: int) -> typing.Optional[float]:
    """sbx's learning-phase SPS: (long - short) steps over the time difference of two runs that differ
    only in length, both past learning_starts (so compilation and the random phase cancel)."""
    seconds = []
    for steps in (learning_starts + 1000, learning_starts + bench.learning_steps):
        done = subprocess.run([bench.sbx_python, "-c", SBX_RUN, str(steps), str(learning_starts), bench.env_id],
                              capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
        found = re.search(r"seconds (\S+)", done.stdout)
        if done.returncode != 0 or not found:
            print(f"sbx could not run ({bench.sbx_python}): {(done.stderr.strip().splitlines() or ['no output'])[-1]}; "
                  "carrying on without it", flush=True)
            return None
        seconds.append(float(found.group(1)))
    return (bench.learning_steps - 1000) / (seconds[1] - seconds[0])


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
    model = cpu_model()
    print(f"machine: {model}; cores this process may use: {len(os.sched_getaffinity(0))}; {jax.devices()}", flush=True)
    # update-only: both agents built once, then short blocks alternated many times (drift-proof)
    timers = {m: update_timer(method_args(m, bench.env_id, total, learning_starts)) for m in methods}
    block = max(1, bench.update_iters // 5)
    gflops = []
    for _ in range(5 * bench.rounds):
        for m in methods:
            results[m]["update/s"].append(timers[m](block))
        gflops.append(matmul_gflops(256, 256, rounds=1))
    sbx = []
    for r in range(bench.rounds):
        for m in methods:
            results[m]["loop SPS"].append(loop_sps(method_args(m, bench.env_id, total, learning_starts)))
            print(f"round {r + 1} {m:>15}: loop SPS {results[m]['loop SPS'][-1]:6.1f}", flush=True)
        if bench.vs_sbx and (r == 0 or sbx):
            sbx.append(sbx_sps(bench, learning_starts))
            if sbx[-1] is None:
                sbx = []
            else:
                print(f"round {r + 1} {'sbx':>15}: learning-phase SPS {sbx[-1]:6.1f}", flush=True)
    rate = statistics.median(gflops)
    print(f"\n{bench.env_id}, batch 256, 256x256 actor and twin critics, interleaved (medians; update-only over "
          f"{5 * bench.rounds} alternating blocks of {block} updates, loop over {bench.rounds} rounds); "
          f"fp32 matmul 256x256x256: {rate:.1f} GFLOP/s (median [{min(gflops):.1f}-{max(gflops):.1f}]):")
    for m in methods:
        u, s = (statistics.median(results[m][k]) for k in ("update/s", "loop SPS"))
        floor_ms = timers[m].flops / rate / 1e6
        k = timers[m].kernels
        print(f"  {m:>15}: update-only {u:6.1f} updates/s ({1e3 / u:5.2f} ms; [{min(results[m]['update/s']):.1f}-"
              f"{max(results[m]['update/s']):.1f}])   training loop {s:6.1f} SPS   loop/update {s / u:5.1%}\n"
              f"  {'':>15}  {timers[m].flops / 1e9:.3f} GFLOP per update, FLOP floor {floor_ms:.2f} ms, update at "
              f"{1e3 / u / floor_ms:.2f}x the floor; kernels per update: {k['fusion']} fusions, {k['dot']} dots, "
              f"{k['copy']} copies")
    base = methods[0]
    for m in methods[1:]:
        ratios = (statistics.median(results[m][k]) / statistics.median(results[base][k]) for k in ("update/s", "loop SPS"))
        print(f"  {m} / {base}: update-only {next(ratios):.1%}, training loop {next(ratios):.1%}")
    if sbx:
        print(f"  sbx: learning-phase SPS {statistics.median(sbx):.1f} (rounds {', '.join(f'{x:.1f}' for x in sbx)}); "
              f"{base} loop SPS / sbx's: {statistics.median(results[base]['loop SPS']) / statistics.median(sbx):.2f}x")


if __name__ == "__main__":
    main(tyro.cli(Bench))
