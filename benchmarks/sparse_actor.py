"""The pruned actor as a deliverable: file size and latency of the SAC actor at sparsity 0.5, 0.9 and
0.93 (ERK, PlaD's reference reading: LayerNorms), Hopper-v4 and Ant-v4 shapes, hidden 256.

Sizes: the actor's dense float32 arrays as flax msgpack (its part of the .cleanrl_model), the
bitmask + values .sparse.npz that --save-model writes, and the same kernels as CSR (int16 column
indices) for comparison. Latency of the deterministic action at batch 1 and 256: the jitted JAX
actor (with its host copy), the dense numpy actor and the sparse (CSR) numpy actor of plad_utils/sparse_actor.py.
Median of interleaved rounds; pin it (taskset -c 1).

    python benchmarks/sparse_actor.py [--rounds 5]
"""
import argparse
import dataclasses
import io
import os
import sys
import tempfile
import time

import jax
import numpy as np
from flax import serialization

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common_prune as cp  # noqa: E402
import plad_sac_jax as sac  # noqa: E402
from plad_utils.machine import cpu_model  # noqa: E402
from plad_utils import sparse_actor  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (the median is reported)")
flags = parser.parse_args()
model = cpu_model()
print(f"machine: {model}; {jax.devices()}")


def csr_bytes(params: dict) -> int:
    arrays = {}
    for name in sparse_actor.LAYERS:
        t = np.asarray(params[name]["kernel"]).T
        rows, cols = np.nonzero(t)
        arrays[f"{name}.indptr"] = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=t.shape[0]))]).astype(np.int32)
        arrays[f"{name}.indices"] = cols.astype(np.int16)
        arrays[f"{name}.values"] = t[rows, cols].astype(np.float32)
        arrays[f"{name}.bias"] = np.asarray(params[name]["bias"], np.float32)
    for name in ("ln1", "ln2"):
        arrays[f"{name}.scale"], arrays[f"{name}.bias"] = (np.asarray(params[name][k]) for k in ("scale", "bias"))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getbuffer().nbytes


def timed(fn, n):
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


SHAPES = {"Hopper-v4": (11, 3), "Ant-v4": (27, 8)}
tmp = tempfile.mkdtemp()
cases, sizes = {}, {}
for env, (obs_dim, act_dim) in SHAPES.items():
    for sparsity in (0.5, 0.9, 0.93):
        args = sac.resolve_args(dataclasses.replace(sac.Args(env_id=env), target_sparsity=sparsity, total_timesteps=100,
                                                    learning_starts=10, prune_start=0, prune_end=10))
        agent = sac.make_sac(args, obs_dim, act_dim, np.ones(act_dim), np.zeros(act_dim))
        counts = sac.PerNetwork(*(cp.target_counts(d, m, 10, 0, 10) for d, m in zip(agent.target_density, agent.masks)))
        state, masks = agent.prune(agent.state, agent.masks, counts, jax.random.PRNGKey(0))
        acting = agent.used_weights_of(state, masks)[0]
        params = jax.device_get(acting)["params"]
        path = os.path.join(tmp, f"{env}-{sparsity}.sparse.npz")
        sparse_actor.save(path, params, args.activation, True, args.dwr_eps, np.ones(act_dim), np.zeros(act_dim))
        sizes[(env, sparsity)] = (len(serialization.to_bytes(jax.device_get(acting))), os.path.getsize(path), csr_bytes(params))
        obs = {b: np.random.default_rng(0).standard_normal((b, obs_dim)).astype(np.float32) for b in (1, 256)}
        cases[(env, sparsity)] = dict(
            jax=lambda o, a=agent, w=acting: np.asarray(a.act_deterministic(w, o)),
            dense=sparse_actor.SparseActor.load(path, sparse=False).act, sparse=sparse_actor.SparseActor.load(path).act,
            obs=obs)

times = {key: {(kind, b): [] for kind in ("jax", "dense", "sparse") for b in (1, 256)} for key in cases}
for _ in range(flags.rounds):
    for key, case in cases.items():
        for kind in ("jax", "dense", "sparse"):
            for b in (1, 256):
                times[key][(kind, b)].append(timed(lambda: case[kind](case["obs"][b]), 200 if b == 1 else 20))

print(f"\n{'env':<10} {'sparsity':>8} | {'dense msgpack':>13} {'bitmask npz':>11} {'CSR npz':>8} {'smaller':>7} | "
      f"{'batch 1 (us): jax':>17} {'np dense':>8} {'np sparse':>9} | {'batch 256 (us): jax':>19} {'np dense':>8} {'np sparse':>9}")
for key, t in times.items():
    dense_size, bitmask_size, csr_size = sizes[key]
    med = {k: 1e6 * float(np.median(v)) for k, v in t.items()}
    print(f"{key[0]:<10} {key[1]:>8g} | {dense_size / 1e3:11.1f}kB {bitmask_size / 1e3:9.1f}kB {csr_size / 1e3:6.1f}kB "
          f"{dense_size / bitmask_size:6.1f}x | {med[('jax', 1)]:17.1f} {med[('dense', 1)]:8.1f} {med[('sparse', 1)]:9.1f} | "
          f"{med[('jax', 256)]:19.1f} {med[('dense', 256)]:8.1f} {med[('sparse', 256)]:9.1f}")
print(f"(median of {flags.rounds} interleaved rounds; the ranges are in the raw lists if needed)")
