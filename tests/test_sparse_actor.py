"""sparse_actor.py: the pruned actor as a bitmask + values file, run by numpy alone."""
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import common_prune as cp
import plad_sac_jax as sac
import sparse_actor


def pruned_actor(tmp_path, **kw):
    """A PlaD actor pruned to 0.9 (ERK), its weights as it computes with them, saved to a .sparse.npz."""
    args = sac.resolve_args(dataclasses.replace(sac.Args(), hidden_dim=64, total_timesteps=100, learning_starts=10,
                                                prune_start=0, prune_end=10, **kw))
    scale, bias = np.array([2.0, 0.5], np.float32), np.array([0.5, -1.0], np.float32)
    agent = sac.make_sac(args, obs_dim=5, action_dim=2, action_scale=scale, action_bias=bias)
    counts = sac.PerNetwork(*(cp.target_counts(d, m, 10, 0, 10) for d, m in zip(agent.target_density, agent.masks)))
    state, masks = agent.prune(agent.state, agent.masks, counts, jax.random.PRNGKey(0))
    # move the biases and LayerNorm parameters off their init, so that a loader that dropped one would show
    state = state._replace(actor_params=jax.tree_util.tree_map(
        lambda x: x + 0.1 * jax.random.normal(jax.random.PRNGKey(x.size), x.shape) * (x.ndim == 1), state.actor_params))
    state = state._replace(actor_params=cp.apply_masks(state.actor_params, masks.actor))
    acting = agent.used_weights_of(state, masks)[0]
    path = str(tmp_path / "actor.sparse.npz")
    sparse_actor.save(path, jax.device_get(acting)["params"], args.activation, agent.actor.layer_norm, args.dwr_eps, scale, bias)
    return agent, acting, path


@pytest.mark.parametrize("form", ["layernorm", "weights"])
def test_numpy_actor_matches_the_jax_actor_on_1000_observations(tmp_path, form):
    """Both DWR forms: the reference reading's LayerNorm stays an operation, Eq. 4's is folded into the
    stored kernels; the action scale and bias are applied; sparse (CSR) and dense numpy agree."""
    agent, acting, path = pruned_actor(tmp_path, dwr_form=form)
    obs = np.random.default_rng(0).standard_normal((1000, 5)).astype(np.float32) * 3
    expected = np.asarray(agent.act_deterministic(acting, jnp.asarray(obs)))
    for sparse in (True, False):
        policy = sparse_actor.SparseActor.load(path, sparse=sparse)
        np.testing.assert_allclose(policy.act(obs), expected, atol=1e-5)
        np.testing.assert_allclose(policy.act(obs[0]), expected[0], atol=1e-5)  # one observation, batch 1
    assert sparse_actor.file_sparsity(path) == pytest.approx(0.9, abs=0.01)


def test_the_file_is_small_and_refuses_another_format(tmp_path):
    """At 0.9 the file is at least 2x smaller than the actor's dense float32 arrays even at hidden 64, where
    ERK keeps the small layers dense (benchmarks/sparse_actor.py measures the paper's shapes); a file that
    stored the zeros would not be."""
    _, acting, path = pruned_actor(tmp_path, dwr_form="layernorm")
    dense_bytes = sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(acting))
    assert os.path.getsize(path) * 2 <= dense_bytes
    saved = dict(np.load(path))
    saved["meta"] = np.array('{"format": 99}')
    with pytest.raises(ValueError, match="format 99"):
        sparse_actor.SparseActor(saved)
    truncated, other = tmp_path / "truncated.npz", tmp_path / "other.npz"
    truncated.write_bytes(open(path, "rb").read()[:300])  # (numpy's EOFError or zipfile's BadZipFile before)
    np.savez(other, x=np.zeros(3))  # (a KeyError before)
    for bad in (truncated, other):
        with pytest.raises(ValueError, match=f"'{bad}' is not a sparse actor file"):
            sparse_actor.SparseActor.load(str(bad))


def test_csr_product_leaves_an_unreached_unit_at_zero():
    """An output unit whose column of the kernel is all pruned (first, middle, last) and a kernel pruned
    entirely: np.add.reduceat would give such a unit its neighbour's product, or index past the end."""
    rng = np.random.default_rng(0)
    kernel = rng.standard_normal((6, 5)).astype(np.float32) * (rng.random((6, 5)) < 0.5)
    kernel[:, [0, 2, 4]] = 0
    kernel[0, 1] = kernel[0, 3] = 1.0  # units 1 and 3 keep at least one weight
    x = rng.standard_normal((3, 6)).astype(np.float32)
    for k in (kernel, np.zeros_like(kernel)):
        np.testing.assert_allclose(sparse_actor.CSRKernel(k).apply(x), x @ k, atol=1e-6)
        np.testing.assert_allclose(sparse_actor.CSRKernel(k).apply(x[0]), x[0] @ k, atol=1e-6)


def test_a_file_whose_arrays_do_not_fit_is_refused_at_load(tmp_path):
    """Kernels of the wrong shape or NaN weights loaded and failed later in act(); a huge declared shape was a
    MemoryError. Each is one ValueError naming the file, at load."""
    _, _, path = pruned_actor(tmp_path, dwr_form="layernorm")
    saved = dict(np.load(path))
    bad = {"a kernel that does not chain": {**saved, "fc2.bias": np.zeros(7, np.float32)},
           "NaN weights": {**saved, "fc1.values": np.full_like(saved["fc1.values"], np.nan)},
           "a huge declared shape": {**saved, "fc1.shape": np.array([10**6, 10**6])},
           "values that do not fit the bitmask": {**saved, "fc_mean.values": saved["fc_mean.values"][:-1]}}
    for what, arrays in bad.items():
        np.savez(tmp_path / "bad.npz", **arrays)
        with pytest.raises(ValueError, match=f"'{tmp_path / 'bad.npz'}' is not a usable sparse actor file"):
            sparse_actor.SparseActor.load(str(tmp_path / "bad.npz"))
