"""Two ways to make PlaD's SAC update cheaper that did not pay on CPU, kept so that they can be
measured again (on a GPU, or another CPU): the twin critics as one ensemble, and a LayerNorm with a
hand-written backward pass.

Times the critic's loss and gradient (both critics, batch 256, hidden 256; the LayerNorm variants as
the reference reading's DWR has them), interleaved rounds, median [range]:
- `twins`: the script's two QNetwork applications (plad_sac_jax.critic_loss);
- `ensemble (stacked at use)`: the members' weights stacked on a leading axis and the critic vmapped
  over it (one batched matmul per layer, sbx's VectorCritic), the storage per member unchanged;
- `ensemble (stored stacked)`: the same with the weights stored as (2, in, out) (no stacking copy);
- `custom-vjp LayerNorm`: one-pass statistics and the textbook LayerNorm backward (two reductions)
  in place of flax's, to see whether XLA's autodiff of flax's LayerNorm leaves kernels to save.
Prints the kernel count of each compiled function (fusions and dots of its entry computation).

    taskset -c 1 python benchmarks/critic_ensemble.py [--rounds 7]
"""
import argparse
import os
import re
import statistics
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import plad_sac_jax as sac  # noqa: E402
from plad_utils.machine import cpu_model  # noqa: E402


@jax.custom_vjp
def layer_norm(x, scale, bias, eps):
    return _layer_norm_fwd(x, scale, bias, eps)[0]


def _layer_norm_fwd(x, scale, bias, eps):
    mean = jnp.mean(x, -1, keepdims=True)
    var = jnp.maximum(jnp.mean(jnp.square(x), -1, keepdims=True) - jnp.square(mean), 0.0)  # one pass, as flax's
    inv = jax.lax.rsqrt(var + eps)
    xhat = (x - mean) * inv
    return xhat * scale + bias, (xhat, inv, scale)


def _layer_norm_bwd(saved, g):
    xhat, inv, scale = saved
    gx = g * scale
    dx = inv * (gx - jnp.mean(gx, -1, keepdims=True) - xhat * jnp.mean(gx * xhat, -1, keepdims=True))
    rows = tuple(range(g.ndim - 1))
    return dx, jnp.sum(g * xhat, rows), jnp.sum(g, rows), None


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


class CustomLayerNorm(nn.Module):
    epsilon: float = 1e-5

    @nn.compact
    def __call__(self, x):
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
        bias = self.param("bias", nn.initializers.zeros, (x.shape[-1],))
        return layer_norm(x, scale, bias, self.epsilon)


class CustomLNCritic(nn.Module):
    """plad_sac_jax.QNetwork with the reference reading's LayerNorms, the LayerNorm swapped (same parameters)."""
    hidden_dim: int = 256

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], -1)
        for i in "12":
            x = nn.relu(CustomLayerNorm(name=f"ln{i}")(nn.Dense(self.hidden_dim, name=f"fc{i}")(x)))
        return nn.Dense(1, name="fc3")(x).squeeze(-1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--iters", type=int, default=200, help="calls per timed block")
    flags = parser.parse_args()
    model = cpu_model()
    print(f"machine: {model}; cores this process may use: {len(os.sched_getaffinity(0))}; {jax.devices()}")
    obs = jax.random.normal(jax.random.PRNGKey(1), (256, 17))
    act = jax.random.normal(jax.random.PRNGKey(2), (256, 6))
    target = jax.random.normal(jax.random.PRNGKey(3), (256,))

    def twins(qf):
        return lambda p: sum(jnp.mean(jnp.square(qf.apply(p[m], obs, act) - target)) for m in ("qf1", "qf2"))

    def stacked(qf):
        return lambda s: jnp.sum(jnp.mean(jnp.square(jax.vmap(qf.apply, (0, None, None))(s, obs, act) - target), -1))

    def stack(p):
        return jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), p["qf1"], p["qf2"])

    variants = {}
    for ln in (False, True):
        qf = sac.QNetwork(256, "relu", ln)
        k1, k2 = jax.random.split(jax.random.PRNGKey(0))
        params = {"qf1": qf.init(k1, obs, act), "qf2": qf.init(k2, obs, act)}
        tag = "LayerNorm" if ln else "plain"
        variants[f"{tag}: twins"] = (twins(qf), params)
        variants[f"{tag}: ensemble (stacked at use)"] = (lambda p, qf=qf: stacked(qf)(stack(p)), params)
        variants[f"{tag}: ensemble (stored stacked)"] = (stacked(qf), stack(params))
        if ln:
            variants[f"{tag}: custom-vjp LayerNorm"] = (twins(CustomLNCritic()), params)
    fns, reference = {}, {}
    for name, (loss, params) in variants.items():
        fns[name] = (jax.jit(jax.value_and_grad(loss)), params)
        value = float(fns[name][0](params)[0])
        tag = name.split(":")[0]
        reference.setdefault(tag, value)
        entry = fns[name][0].lower(params).compile().as_text().split("ENTRY", 1)[1]
        fusions, dots = (len(re.findall(rf"= \S+ {op}\(", entry)) for op in ("fusion", "dot"))
        print(f"{name:<40} loss {value:.6f} (vs twins {value - reference[tag]:+.1e}); {fusions} fusions, {dots} dots")
    times = {name: [] for name in fns}
    for _ in range(flags.rounds):
        for name, (fn, params) in fns.items():
            jax.block_until_ready(fn(params))
            t0 = time.perf_counter()
            for _ in range(flags.iters):
                out = fn(params)
            jax.block_until_ready(out)
            times[name].append((time.perf_counter() - t0) / flags.iters * 1e3)
    print(f"\ncritic loss + gradient, batch 256, hidden 256, ms (median [range] of {flags.rounds} interleaved rounds):")
    for name, t in times.items():
        base = statistics.median(times[name.split(":")[0] + ": twins"])
        print(f"  {name:<40} {statistics.median(t):6.2f} [{min(t):.2f}-{max(t):.2f}]  {statistics.median(t) / base:6.1%} of twins")


if __name__ == "__main__":
    main()
