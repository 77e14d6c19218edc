"""What the online plasticity metrics cost a SAC run: one jitted `diagnostics` call (pre-activation
RMS, entropy, dormant units, the SVDs for srank and effective rank, the losses' gradients; with its
host copy) every --log-freq steps and the host-side grown fraction every --track-wsr-freq steps,
against the jitted update that runs at every step, on Hopper-v4 and Ant-v4 shapes, dense SAC and
PlaD (reference reading). Medians of interleaved rounds, one process (pin it: taskset -c 1).

    python benchmarks/plasticity_cost.py [--rounds 5]
"""
import argparse
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import plasticity as pl  # noqa: E402
from plad_utils import buffers  # noqa: E402
import plad_sac_jax as sac  # noqa: E402
from plad_utils.machine import cpu_model  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (the median is reported)")
parser.add_argument("--updates", type=int, default=200, help="updates timed per round")
flags = parser.parse_args()
model = cpu_model()
print(f"machine: {model}; {jax.devices()}")

SHAPES = {"Hopper-v4": (11, 3), "Ant-v4": (27, 8)}
METHODS = {"dense": dict(prune_method="dense"), "plad": dict(prune_method="plad")}
cases = {}
for env, (obs_dim, act_dim) in SHAPES.items():
    for name, kw in METHODS.items():
        args = sac.resolve_args(sac.Args(env_id=env, **kw))
        agent = sac.make_sac(args, obs_dim, act_dim, np.ones(act_dim), np.zeros(act_dim))
        rng = np.random.default_rng(0)
        batch = buffers.Batch(rng.standard_normal((256, obs_dim), np.float32), rng.uniform(-1, 1, (256, act_dim)).astype(np.float32),
                          rng.standard_normal(256).astype(np.float32), rng.standard_normal((256, obs_dim), np.float32),
                          np.zeros(256, np.float32), np.zeros(256, np.float32))
        state, masks = agent.state, agent.masks
        state, _, info = agent.update(state, masks, batch)  # compile both
        jax.device_get(agent.diagnostics(state, masks, batch))
        cases[(env, name)] = (args, agent, state, masks, batch)

times = {key: {"update": [], "diagnostics": [], "grown": []} for key in cases}
for _ in range(flags.rounds):
    for key, (args, agent, state, masks, batch) in cases.items():
        t = time.perf_counter()
        s = state
        for _ in range(flags.updates):
            s, acting, info = agent.update(s, masks, batch)
        jax.block_until_ready(s)
        times[key]["update"].append((time.perf_counter() - t) / flags.updates)
        t = time.perf_counter()
        for _ in range(5):
            jax.device_get(agent.diagnostics(s, masks, batch))
        times[key]["diagnostics"].append((time.perf_counter() - t) / 5)
        old, new = agent.used_weights_of(state, masks), agent.used_weights_of(s, masks)
        t = time.perf_counter()
        for o, n, m in zip(old, new, masks):
            pl.growing_fraction(jax.device_get(n), jax.device_get(o), m)
        times[key]["grown"].append(time.perf_counter() - t)

print(f"{'env':<11} {'method':<6} {'update ms':>9} {'diagnostics ms':>14} {'grown ms':>8} {'share of the run':>17}  "
      f"(--log-freq {sac.Args.log_freq}, --track-wsr-freq {sac.Args.track_wsr_freq}; median of {flags.rounds} rounds [range])")
for (env, name), t in times.items():
    args = cases[(env, name)][0]
    med = {k: float(np.median(v)) for k, v in t.items()}
    shares = [(d + g * args.log_freq / args.track_wsr_freq) / (u * args.log_freq)
              for u, d, g in zip(t["update"], t["diagnostics"], t["grown"])]
    print(f"{env:<11} {name:<6} {med['update'] * 1e3:9.2f} {med['diagnostics'] * 1e3:14.1f} {med['grown'] * 1e3:8.1f} "
          f"{100 * np.median(shares):16.2f}%  [{100 * min(shares):.2f}-{100 * max(shares):.2f}%]")
