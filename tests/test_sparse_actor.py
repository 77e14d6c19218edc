"""plad_utils/sparse_actor.py: the pruned actor as a bitmask + values file, run by numpy alone."""
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import common_prune as cp
import plad_sac_jax as sac
from plad_utils import sparse_actor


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


def test_every_member_is_checked_for_its_dtype_shape_range_and_size_before_use(tmp_path):
    """Issue 55, items 7, 11, 12 and 13: an ln_eps of -1e9, an action_scale of shape (3, 1), complex or
    float-shaped members, a meta that is a JSON list and an ln1.scale of the wrong shape loaded, and act() gave NaN,
    a wrong shape or a traceback; an extra compressed member of 1 GiB was decompressed (3.4 GB peak); an activation
    "tanh" was "no 'tanh' in it". Each is one ValueError naming the file and the member, at load, and the extra or
    oversized member is refused from the zip's directory before it is read."""
    _, _, path = pruned_actor(tmp_path, dwr_form="layernorm")
    saved = dict(np.load(path))
    meta = json.loads(str(saved["meta"]))
    with_meta = lambda **kw: {**saved, "meta": np.array(json.dumps({**meta, **kw}))}  # noqa: E731
    bad = {"its ln_eps -1000000000.0 is not in": with_meta(ln_eps=-1e9),
           "its ln_eps 0 is not in": with_meta(ln_eps=0),
           "action_scale \\(3, 1\\)": {**saved, "action_scale": np.ones((3, 1), np.float32)},
           "fc1.values is of complex64, not a float": {**saved, "fc1.values": saved["fc1.values"].astype(np.complex64)},
           "fc2's declared shape is of float64, not integers": {**saved, "fc2.shape": saved["fc2.shape"].astype(np.float64)},
           "its meta is a JSON list, not an object": {**saved, "meta": np.array("[1, 2]")},
           "ln1.scale is of shape \\(7,\\)": {**saved, "ln1.scale": np.ones(7, np.float32)},
           "its activation 'tanh' is not one this loader runs \\(relu, leaky_relu, sigmoid\\)": with_meta(activation="tanh"),
           "its layer_norm 'yes' is not true or false": with_meta(layer_norm="yes"),
           "members the format has not: extra": {**saved, "extra": np.zeros(1 << 20, np.float32)},
           "its fc1.values declares .* bytes, more than its declared shape allows":
               {**saved, "fc1.values": np.zeros(64 * int(np.prod(saved["fc1.shape"])), np.float32)}}
    for message, arrays in bad.items():
        np.savez_compressed(tmp_path / "bad.npz", **arrays)
        with pytest.raises(ValueError, match=f"'{tmp_path / 'bad.npz'}' is not a usable sparse actor file: .*{message}"):
            sparse_actor.SparseActor.load(str(tmp_path / "bad.npz"))
