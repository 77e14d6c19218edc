"""The DQN update against its FLOP floor, and where a training step's time goes (the side-by-side with CleanRL's
dqn_atari_jax.py is benchmarks/dqn_sps.py --vs-cleanrl).

    taskset -c 1 python benchmarks/dqn_floor.py [--rounds 5] [--no-env]

- The update's FLOPs from XLA's cost analysis (Nature CNN, batch 32, Breakout's 4 actions), dense and PlaD at 0.9
  (ERK masks; the masked forward computes as dense: the FLOPs are a dense network's); and, to tell PlaD's parts
  apart, dense DQN with DWR and PlaD without it.
- The rate of the network's own heaviest ops, timed here: the first convolution (8x8 stride 4 on 4x84x84, batch
  32) and the 3136x512 matmul, each jitted alone; the floor is the update's FLOPs at the faster of the two rates.
- A training step's shares, dense and PlaD, in the loop's order on the real env: acting (batch-1 greedy forward), the env step,
  the replay memory's add, its sample of 32 (every 4th step) and the update (every 4th step).
- --no-env: random frames instead of Breakout's, and no shares (for a machine without OpenCV, which gymnasium's
  Atari preprocessing needs; the update's cost does not depend on the frames' content).
"""
import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import plad_dqn_jax as dqn  # noqa: E402
from plad_utils.buffers import FrameReplayMemory  # noqa: E402
from plad_utils.machine import cpu_model  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--rounds", type=int, default=5, help="rounds (medians are reported)")
parser.add_argument("--updates", type=int, default=50, help="updates timed per round")
parser.add_argument("--steps", type=int, default=400, help="env steps timed per round for the shares")
parser.add_argument("--no-env", action="store_true", help="random frames, no env and no shares (no OpenCV needed)")
flags = parser.parse_args()
model = cpu_model()
print(f"machine: {model}; {jax.devices()}")


def cost_flops(compiled) -> float:
    cost = compiled.cost_analysis()
    return (cost[0] if isinstance(cost, (list, tuple)) else cost).get("flops", float("nan"))


def timed(fn, *inputs, repeats: int) -> float:
    jax.block_until_ready(fn(*inputs))
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn(*inputs)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats


noise = np.random.default_rng(0)  # (--no-env's frames)
env = None if flags.no_env else dqn.make_env("BreakoutNoFrameskip-v4", seed=1)
obs = noise.integers(0, 256, (4, 84, 84), dtype=np.uint8) if env is None else env.reset(seed=1)[0]
n_actions = 4 if env is None else env.action_space.n  # (Breakout's)
memory = FrameReplayMemory(20_000, seed=1)
memory.start_episode(obs)
for _ in range(2000):  # (enough transitions to sample from)
    if env is None:
        obs, reward, terminated, truncated = np.concatenate([obs[1:], noise.integers(0, 256, (1, 84, 84), dtype=np.uint8)]), 0.0, False, False
    else:
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    memory.add(0, float(reward), obs, terminated)
    if terminated or truncated:
        obs, _ = env.reset()
        memory.start_episode(obs)
batch = memory.sample(32)

agents = {}
# PlaD's parts apart: dense DQN with DWR (no masks) and PlaD without DWR (masks only); their update times only
SETTINGS = {"dense": dict(prune_method="dense"), "plad": dict(prune_method="plad"),
            "dense --dwr": dict(prune_method="dense", dwr=True), "plad --no-dwr": dict(prune_method="plad", dwr=False)}
for method, setting in SETTINGS.items():
    pruned = setting["prune_method"] == "plad"
    reset = dict(memory_reset_interval=200_000, collection_after_reset=5000) if pruned else {}  # (no reset)
    args = dqn.resolve_args(dqn.Args(total_timesteps=100_000, learning_starts=1000, buffer_size=20_000, track_wsr_freq=0,
                                     **setting, **reset))
    agent = dqn.make_dqn(args, n_actions, obs)
    masks = agent.masks
    if pruned:  # at 0.9 now (the schedule's end)
        counts = jax.tree_util.tree_map(lambda d, m: None if m is None else jnp.int32(max(1, round(m.size * d))),
                                        agent.target_density, masks, is_leaf=lambda x: x is None)
        state, masks = agent.prune(agent.state, masks, counts, jax.random.PRNGKey(0))
    else:
        state = agent.state
    flops = cost_flops(agent.update.lower(state, masks, batch).compile())
    agents[method] = (agent, state, masks, flops)
    print(f"{method}: {flops / 1e9:.3f} GFLOP per update (XLA cost analysis)")

x = jnp.asarray(np.random.default_rng(0).random((32, 84, 84, 4), np.float32))
kernel = jnp.asarray(np.random.default_rng(1).standard_normal((8, 8, 4, 32), np.float32))
conv = jax.jit(lambda x, k: jax.lax.conv_general_dilated(x, k, (4, 4), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")))
a = jnp.asarray(np.random.default_rng(2).standard_normal((32, 3136), np.float32))
w = jnp.asarray(np.random.default_rng(3).standard_normal((3136, 512), np.float32))
matmul = jax.jit(lambda a, w: a @ w)
rates = {"conv1": (conv, (x, kernel)), "fc 3136x512": (matmul, (a, w))}
rate_of = {name: cost_flops(fn.lower(*inp).compile()) for name, (fn, inp) in rates.items()}

results = {name: [] for name in list(agents) + list(rates)}
for _ in range(flags.rounds):
    for method, (agent, state, masks, _) in agents.items():
        results[method].append(timed(lambda s: agent.update(s, masks, batch)[1], state, repeats=flags.updates))
    for name, (fn, inp) in rates.items():
        results[name].append(rate_of[name] / timed(fn, *inp, repeats=200))
agent, state, masks, _ = agents["plad"]
plad_weights = jax.jit(lambda p: dqn.used_weights(p, masks, agent.heads, agent.args))  # (what a cached target would save)
used_ms = np.median([timed(plad_weights, state.target_params, repeats=flags.updates) for _ in range(flags.rounds)])
best = max(np.median(results[name]) for name in rates)
for name in rates:
    print(f"{name}: {np.median(results[name]) / 1e9:.1f} GFLOP/s (median of {flags.rounds})")
for method, (_, _, _, f) in agents.items():
    ms, floor = 1e3 * np.median(results[method]), 1e3 * f / best
    print(f"{method} update: {ms:.2f} ms (range {1e3 * min(results[method]):.2f}-{1e3 * max(results[method]):.2f}); "
          f"floor {floor:.2f} ms at {best / 1e9:.1f} GFLOP/s: {ms / floor:.2f}x the floor")

print(f"PlaD's used weights (masks, DWR) of one network, forward alone: {1e3 * used_ms:.2f} ms; the update computes them "
      "for the target, the online network (and its gradient) and the acting weights")
if env is None:
    print("--no-env: no training step's shares")
    sys.exit(0)


def step_shares(method: str, obs):
    """Seconds per part of flags.rounds * flags.steps training steps of `method`, in the loop's order."""
    agent, state, masks, _ = agents[method]
    acting = dqn.used_weights(state.q_params, masks, agent.heads, agent.args)
    shares = {"act": 0.0, "env": 0.0, "memory add": 0.0, "sample": 0.0, "update": 0.0}
    for step in range(flags.rounds * flags.steps):
        t0 = time.perf_counter()
        action = int(agent.greedy(acting, obs[None])[0])
        t1 = time.perf_counter()
        obs, reward, terminated, truncated, _ = env.step(action)
        t2 = time.perf_counter()
        memory.add(action, float(reward), obs, terminated)
        if terminated or truncated:
            obs, _ = env.reset()
            memory.start_episode(obs)
        t3 = time.perf_counter()
        shares["act"], shares["env"], shares["memory add"] = shares["act"] + t1 - t0, shares["env"] + t2 - t1, shares["memory add"] + t3 - t2
        if step % 4 == 0:
            t4 = time.perf_counter()
            b = memory.sample(32)
            t5 = time.perf_counter()
            state, acting, loss, _ = agent.update(state, masks, b)
            jax.block_until_ready(loss)
            shares["sample"] += t5 - t4
            shares["update"] += time.perf_counter() - t5
    return shares, obs


n = flags.rounds * flags.steps
for method in ("dense", "plad"):
    shares, obs = step_shares(method, obs)
    total = sum(shares.values())
    print(f"a training step ({method}, update every 4 steps): {1e3 * total / n:.2f} ms, {n / total:.1f} steps/s: "
          + ", ".join(f"{k} {100 * v / total:.0f}% ({1e3 * v / n:.2f} ms)" for k, v in shares.items()))
