"""What a checkpoint costs: bytes on disk and seconds to write, for plad_sac_jax.py's parameter
file and replay-buffer rows (partial and full buffer), and for plad_dqn_jax.py's frame memory
(100k and 1M slots; with the process's peak RSS).

The buffer part of a checkpoint holds only the rows added since the previous checkpoint (the
ring is append-only between resets), so with `--checkpoint-freq 50000` each checkpoint writes
50k rows whatever the buffer's size; a resumed run reads every row file the checkpoint lists.
The same functions the script uses (ReplayBuffer.rows, np.savez, save_atomic, flax msgpack)
are timed here on random data.

    python benchmarks/checkpoint_cost.py [--env-ids Hopper-v4 Ant-v4] [--sps 100] [--dqn-capacities 100000 1000000]
"""

import dataclasses
import os
import resource
import sys
import tempfile
import time

import gymnasium as gym
import numpy as np
import tyro
from flax import serialization

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import plad_dqn_jax as dqn  # noqa: E402
import plad_sac_jax as sac  # noqa: E402
from plad_utils.checkpoints import ring_pieces  # noqa: E402
from plad_utils.machine import cpu_model  # noqa: E402
from plad_utils.safe_files import save_atomic  # noqa: E402


@dataclasses.dataclass
class Bench:
    env_ids: tuple[str, ...] = ("Hopper-v4", "Ant-v4")
    """MuJoCo envs (their observation and action sizes set the row size)"""
    buffer_size: int = 1_000_000
    """capacity of the replay buffer (Table 7: 1M)"""
    rows: tuple[int, ...] = (50_000, 1_000_000)
    """rows written by one checkpoint: 50k (--checkpoint-freq 50000) and a full buffer (a first checkpoint at 1M)"""
    sps: float = 100.0
    """training steps per second the overhead is computed at (the learning checks ran at 80-100 on this CPU)"""
    checkpoint_freq: int = 50_000
    """env steps between checkpoints, for the overhead figure"""
    dqn_capacities: tuple[int, ...] = (100_000, 1_000_000)
    """DQN frame-memory sizes to measure (a 1M memory takes 7.1 GB of RAM and of disk; () to skip)"""


def time_write(path: str, data: bytes) -> float:
    t0 = time.perf_counter()
    save_atomic(path, data)
    return time.perf_counter() - t0


def main(b: Bench):
    print(f"machine: {cpu_model()}")
    for env_id in b.env_ids:
        env = gym.make(env_id)
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        rb = sac.ReplayBuffer(b.buffer_size, obs_dim, act_dim, seed=0)
        rng = np.random.default_rng(0)
        for k in sac.ReplayBuffer.FIELDS:  # a full buffer of random rows
            arr = getattr(rb, k)
            arr[...] = rng.standard_normal(arr.shape).astype(arr.dtype)
        rb.written, rb.size = b.buffer_size, b.buffer_size
        args = sac.resolve_args(sac.Args(env_id=env_id))
        agent = sac.make_sac(args, obs_dim, act_dim, np.ones(act_dim), np.zeros(act_dim))
        params = serialization.msgpack_serialize({"state": serialization.to_state_dict(agent.state._asdict()),
                                                  "masks": serialization.to_state_dict(agent.masks._asdict())})
        with tempfile.TemporaryDirectory(dir=".") as tmp:
            t_params = time_write(os.path.join(tmp, "params.msgpack"), params)
            print(f"{env_id}: parameter file {len(params) / 1e6:.1f} MB, written in {t_params:.3f} s")
            for n in b.rows:
                t0 = time.perf_counter()
                path = os.path.join(tmp, f"rows_{n}.npz")
                save_atomic(path, lambda f: np.savez(f, **rb.rows(rb.written - n, rb.written)))
                t_rows = time.perf_counter() - t0
                total = t_params + t_rows
                line = f"{env_id}: {n:>9,d} buffer rows: {os.path.getsize(path) / 1e6:7.1f} MB, written in {t_rows:.2f} s"
                if n == min(b.checkpoint_freq, b.buffer_size):
                    overhead = total / (b.checkpoint_freq / b.sps)
                    line += f"; every {b.checkpoint_freq} steps at {b.sps:g} SPS: {100 * overhead:.2f}% of the run"
                print(line)
    dqn_memory(b)


def dqn_memory(b: Bench):
    """The frame memory's checkpoint: the slots since the last checkpoint, in ring pieces, each
    written straight from the arrays (no copy)."""
    for capacity in b.dqn_capacities:
        rb = dqn.FrameReplayMemory(capacity, seed=0)
        rng = np.random.default_rng(0)
        for start in range(0, capacity, 10_000):  # touch every page, as a full memory does
            rb.frames[start:start + 10_000] = rng.integers(0, 256, rb.frames[start:start + 10_000].shape, np.uint8)
        rb.next_slot, rb.oldest = capacity + capacity // 3, capacity // 3  # full, and wrapped around the ring
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
        with tempfile.TemporaryDirectory(dir=".") as tmp:
            for n in sorted({min(b.checkpoint_freq, capacity), capacity}):
                t0, size = time.perf_counter(), 0
                for a, c in ring_pieces(rb.next_slot - n, rb.next_slot, capacity):
                    path = os.path.join(tmp, f"rows_{a}_{c}.npz")
                    save_atomic(path, lambda f: np.savez(f, **rb.rows(a, c)))
                    size += os.path.getsize(path)
                    os.remove(path)
                print(f"DQN frame memory of {capacity:,d} ({rb.nbytes / 1e9:.2f} GB, peak RSS {rss:.2f} GB): "
                      f"{n:>9,d} slots: {size / 1e9:.3f} GB written in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main(tyro.cli(Bench))
