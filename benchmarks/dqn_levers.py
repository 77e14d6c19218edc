"""Levers on the DQN update's convolutions, each timed against today's form in interleaved rounds.

The function timed is the TD loss's gradient of the Nature CNN (batch 32; the online network on the
batch, the target network on the next observations), as jax.jit compiles it. Its parameters are plain
arrays, so only the network's form differs between the variants:

- today: frames stored (batch, 4, 84, 84) uint8; the network transposes to NHWC and divides by 255
  (plad_dqn_jax.QNetwork).
- nhwc-stored: frames already (batch, 84, 84, 4): no transpose inside (the replay memory would stack
  them along the last axis when sampling).
- nchw-conv: the uint8 NCHW frames go to the first convolution as they are (dimension numbers NCHW).
- scale-in-kernel: uint8 to float with no division; 1/255 is folded into the first kernel.
- patches-conv1: the first convolution as patches and one matmul (im2col), the others as today.

Each variant's Q-values are checked against today's before timing.

    taskset -c 1 python benchmarks/dqn_levers.py [--rounds 5]
"""
import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from plad_utils.machine import cpu_model  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (medians and ranges are reported)")
parser.add_argument("--calls", type=int, default=30, help="gradient calls timed per variant and round")
flags = parser.parse_args()
model = cpu_model()
print(f"machine: {model}; {jax.devices()}")

BATCH = 32
CONVS = [((8, 8, 4, 32), 4), ((4, 4, 32, 64), 2), ((3, 3, 64, 64), 1)]  # (HWIO kernel, stride)
rng = np.random.default_rng(0)
params = {f"conv{i + 1}": jnp.asarray(rng.standard_normal(shape, np.float32) * 0.05) for i, (shape, _) in enumerate(CONVS)}
params["fc1"] = jnp.asarray(rng.standard_normal((3136, 512), np.float32) * 0.02)
params["q_head"] = jnp.asarray(rng.standard_normal((512, 4), np.float32) * 0.02)
frames = rng.integers(0, 256, (BATCH, 4, 84, 84), dtype=np.uint8)
NHWC = ("NHWC", "HWIO", "NHWC")


def conv(x, kernel, stride, numbers=NHWC):
    return lax.conv_general_dilated(x, kernel, (stride, stride), "VALID", dimension_numbers=numbers)


def conv_patches(x, kernel, stride):
    kh, kw, c, o = kernel.shape
    patches = lax.conv_general_dilated_patches(x, (kh, kw), (stride, stride), "VALID", dimension_numbers=NHWC)
    return patches @ jnp.transpose(kernel, (2, 0, 1, 3)).reshape(c * kh * kw, o)  # (patches are channel-major)


def first_layer(p, x, variant):
    k = p["conv1"]
    if variant == "today":
        return conv(jnp.transpose(x, (0, 2, 3, 1)) / 255.0, k, 4)
    if variant == "nhwc-stored":
        return conv(x / 255.0, k, 4)
    if variant == "nchw-conv":
        return conv(x / 255.0, k, 4, ("NCHW", "HWIO", "NHWC"))
    if variant == "scale-in-kernel":
        return conv(jnp.transpose(x, (0, 2, 3, 1)).astype(jnp.float32), k / 255.0, 4)
    if variant == "patches-conv1":
        return conv_patches(jnp.transpose(x, (0, 2, 3, 1)) / 255.0, k, 4)
    raise KeyError(variant)


VARIANTS = ("today", "nhwc-stored", "nchw-conv", "scale-in-kernel", "patches-conv1")


def q_values(p, x, variant):
    x = jax.nn.relu(first_layer(p, x, variant))
    for i, (_, stride) in list(enumerate(CONVS))[1:]:
        x = jax.nn.relu(conv(x, p[f"conv{i + 1}"], stride))
    return jax.nn.relu(x.reshape(BATCH, -1) @ p["fc1"]) @ p["q_head"]


def td_gradient(variant):
    def loss(p, target, obs, next_obs):
        next_q = q_values(target, next_obs, variant).max(-1)
        return jnp.mean(jnp.square(q_values(p, obs, variant)[:, 0] - next_q))
    return jax.jit(jax.grad(loss))


inputs = {v: jnp.asarray(np.ascontiguousarray(frames.transpose(0, 2, 3, 1)) if v == "nhwc-stored" else frames) for v in VARIANTS}
reference = q_values(params, inputs["today"], "today")
for v in VARIANTS:
    error = float(jnp.abs(q_values(params, inputs[v], v) - reference).max())
    assert error < 1e-4, f"{v}: Q-values differ from today's by {error}"
grads = {v: td_gradient(v) for v in VARIANTS}


def timed(v) -> float:
    x = inputs[v]
    jax.block_until_ready(grads[v](params, params, x, x))
    start = time.perf_counter()
    for _ in range(flags.calls):
        out = grads[v](params, params, x, x)
    jax.block_until_ready(out)
    return 1e3 * (time.perf_counter() - start) / flags.calls


results = {v: [] for v in VARIANTS}
for _ in range(flags.rounds):
    for v in VARIANTS:
        results[v].append(timed(v))
base = np.median(results["today"])
print(f"TD-loss gradient, Nature CNN, batch 32, {flags.rounds} interleaved rounds of {flags.calls} calls (median [range]):")
for v in VARIANTS:
    m = np.median(results[v])
    print(f"  {v:>16}: {m:6.1f} ms [{min(results[v]):.1f}-{max(results[v]):.1f}]  {m / base:6.1%} of today's")
