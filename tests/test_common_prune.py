"""The pruning rules, schedule, DWR and plasticity metrics of common_prune.py, pinned to
numbers computed by hand or by Jaxpruner."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import common_prune as cp
import plasticity as pl


def net(shapes, seed=0):
    """A flax-like params tree with one kernel and bias per layer."""
    keys = jax.random.split(jax.random.PRNGKey(seed), len(shapes))
    return {"params": {f"l{i}": {"kernel": jax.random.normal(k, s), "bias": jnp.zeros(s[-1])}
                       for i, (k, s) in enumerate(zip(keys, shapes))}}


# --- ERK ------------------------------------------------------------------------------

ANT_ACTOR = [(27, 256), (256, 256), (256, 8), (256, 8)]
ANT_CRITIC = [(35, 256), (256, 256), (256, 1)]


@pytest.mark.parametrize(
    "sparsity, actor, critic",
    [  # Jaxpruner's own output for SAC on Ant-v4 (google-research/jaxpruner, jaxpruner/sparsity_distributions.py)
        (0.5, [1.0, 0.4160, 1.0, 1.0], [1.0, 0.4297, 1.0]),
        (0.8, [0.5776, 0.1102, 1.0, 1.0], [0.5944, 0.1430, 1.0]),
        (0.9, [0.2369, 0.0452, 0.7460, 0.7460], [0.2920, 0.0702, 1.0]),
        (0.93, [0.1659, 0.0317, 0.5223, 0.5223], [0.2013, 0.0484, 1.0]),
    ],
)
def test_erk_matches_jaxpruner_reference(sparsity, actor, critic):
    np.testing.assert_allclose(cp.erk_densities_from_shapes(ANT_ACTOR, sparsity), actor, atol=6e-5)
    np.testing.assert_allclose(cp.erk_densities_from_shapes(ANT_CRITIC, sparsity), critic, atol=6e-5)


def test_erk_matches_formula():
    # (2, 8): N=16, raw 10/16; (8, 8): N=64, raw 16/64. S=0.5: zeros 8 and 32, so
    # eps = (8 + 32) / (10 + 16) and both densities are below 1.
    eps = 40 / 26
    np.testing.assert_allclose(cp.erk_densities_from_shapes([(2, 8), (8, 8)], 0.5), [eps * 10 / 16, eps * 16 / 64])


def test_erk_forces_a_layer_dense_and_resolves_the_budget():
    # S=0.3: first eps = 57/26 gives the (2, 8) layer density 1.37 > 1, so it is made dense;
    # the solve again: rhs = -floor(0.3*16) + (64 - floor(0.3*64)) = -4 + 45 = 41, divisor 16.
    d = cp.erk_densities_from_shapes([(2, 8), (8, 8)], 0.3)
    np.testing.assert_allclose(d, [1.0, (41 / 16) * (16 / 64)])
    kept = 16 * d[0] + 64 * d[1]
    assert kept == pytest.approx(80 - math.floor(0.3 * 16) - math.floor(0.3 * 64))


def test_erk_of_a_tree_skips_biases_and_keeps_the_budget():
    params = net([(11, 64), (64, 64), (64, 3)])
    d = cp.erk_densities(params, 0.8)
    assert all(d["params"][f"l{i}"]["bias"] is None for i in range(3))
    sizes = [11 * 64, 64 * 64, 64 * 3]
    kept = sum(d["params"][f"l{i}"]["kernel"] * n for i, n in enumerate(sizes))
    assert kept == pytest.approx(sum(n - math.floor(0.8 * n) for n in sizes))


def test_erk_twin_tree_equals_single_network():
    single = cp.erk_densities_from_shapes(ANT_CRITIC, 0.9)
    twin = cp.erk_densities_from_shapes(ANT_CRITIC + ANT_CRITIC, 0.9)
    np.testing.assert_allclose(twin, single + single)


def test_uniform_densities():
    d = cp.uniform_densities(net([(4, 5), (5, 6)]), 0.75)
    assert d["params"]["l0"]["kernel"] == d["params"]["l1"]["kernel"] == pytest.approx(0.25)


# --- Schedule -------------------------------------------------------------------------


def test_polynomial_schedule_endpoints_and_monotone():
    target, start, end = 0.9, 1000, 5000
    assert cp.polynomial_sparsity(0, target, start, end) == 0.0
    assert cp.polynomial_sparsity(start, target, start, end) == 0.0
    assert cp.polynomial_sparsity(end, target, start, end) == pytest.approx(target)
    assert cp.polynomial_sparsity(10 * end, target, start, end) == pytest.approx(target)
    mid = cp.polynomial_sparsity(3000, target, start, end)
    assert mid == pytest.approx(target * (1 - 0.5**3))
    values = [cp.polynomial_sparsity(t, target, start, end) for t in range(0, 6000, 50)]
    assert all(b >= a for a, b in zip(values, values[1:]))


def test_prune_steps_every_freq_and_at_end():
    steps = [t for t in range(0, 3000) if cp.is_prune_step(t, 100, 2550, 500)]
    assert steps == [100, 600, 1100, 1600, 2100, 2550]


def test_memory_reset_every_interval_but_never_at_the_last_step():
    """Catches a reset at the run's last step (an emptied buffer nobody trains on, which the SAC
    script's count of gradient steps would also get wrong) and a reset when --no-memory-reset."""
    due = [s for s in range(1, 1001) if cp.memory_reset_due(s, True, 250, 1000)]
    assert due == [250, 500, 750]
    assert not any(cp.memory_reset_due(s, False, 250, 1000) for s in range(1, 1001))


# --- Mask rules -----------------------------------------------------------------------


def test_forward_flops_count_two_per_unpruned_kernel_weight_and_a_conv_weight_per_output_position():
    """Biases and LayerNorm scales are not counted, pruned weights are skipped, a kernel without a mask
    counts whole; a conv kernel's weights are used once per output position, and without its positions
    it is refused."""
    params = {"fc1": {"kernel": jnp.ones((3, 4)), "bias": jnp.ones(4)}, "ln1": {"scale": jnp.ones(4)},
              "fc2": {"kernel": jnp.ones((4, 2)), "bias": jnp.ones(2)}}
    assert cp.forward_flops(params) == 2 * (12 + 8)
    masks = cp.init_masks(params)
    masks["fc1"]["kernel"] = masks["fc1"]["kernel"].at[0].set(0.0)  # 4 of 12 pruned
    assert cp.forward_flops(params, masks) == 2 * (8 + 8)
    masks["fc2"]["kernel"] = None
    assert cp.forward_flops(params, masks) == 2 * (8 + 8)
    conv = {"conv": {"kernel": jnp.ones((8, 8, 4, 32))}, "fc": {"kernel": jnp.ones((6, 2))}}
    with pytest.raises(ValueError, match="conv/kernel has shape .8, 8, 4, 32., a conv kernel: give its output positions"):
        cp.forward_flops(conv)
    conv_masks = cp.init_masks(conv)
    conv_masks["conv"]["kernel"] = conv_masks["conv"]["kernel"].at[0].set(0.0)  # 1024 of 8192 pruned
    assert cp.forward_flops(conv, conv_masks, {"conv/kernel": 400}) == 2 * (7168 * 400 + 12)


def test_topk_mask_exact_count_with_ties():
    scores = jnp.array([[1.0, 1.0, 1.0], [1.0, 0.0, 2.0]])
    for k in range(7):
        assert int(cp.topk_mask(scores, k).sum()) == k
    assert bool(cp.topk_mask(scores, 1)[1, 2])


def test_magnitude_prune_removes_smallest_magnitudes():
    w = jnp.array([[0.1, -3.0, 0.5], [-0.2, 2.0, -0.05]])
    params = {"k": w, "b": jnp.ones(3)}
    masks = cp.init_masks(params)
    new = cp.magnitude_prune(params, masks, {"k": jnp.int32(3), "b": None})
    np.testing.assert_array_equal(new["k"], [[0, 1, 1], [0, 1, 0]])
    assert new["b"] is None


def _schedule_run(rule, seed=0):
    """Prune a 3-layer net along an ERK schedule, perturbing weights between mask updates
    and giving pruned positions huge weights, to catch any regrowth."""
    params = net([(11, 64), (64, 64), (64, 3)], seed)
    masks = cp.init_masks(params)
    target = cp.erk_densities(params, 0.9)
    start, end, freq = 0, 1000, 100
    rng = np.random.default_rng(seed)
    for step in range(start, end + 1, freq):
        counts = cp.target_counts(target, masks, step, start, end)
        new_masks = rule(params, masks, counts, jax.random.PRNGKey(step))
        leaves = zip(*(jax.tree_util.tree_leaves(t) for t in (new_masks, masks, counts)))
        for i, (m, old, k) in enumerate(leaves):
            assert int(m.sum()) == int(k), f"layer {i} at step {step}"
            assert not np.any((np.asarray(m) > 0) & (np.asarray(old) == 0)), f"layer {i} regrew at step {step}"
        masks = new_masks
        # the optimizer moves weights; pruned positions get large values that magnitude would love
        params = jax.tree_util.tree_map(lambda w: w + 0.1 * rng.standard_normal(w.shape), params)
        params = jax.tree_util.tree_map(lambda m, w: w if m is None else jnp.where(m > 0, w, 100.0),
                                        masks, params, is_leaf=lambda x: x is None)
    return masks, target


@pytest.mark.parametrize("method", ["magnitude", "random"])
def test_masks_reach_density_exactly_and_never_regrow(method):
    if method == "magnitude":
        rule = lambda p, m, c, key: cp.magnitude_prune(p, m, c)  # noqa: E731
    else:
        rule = lambda p, m, c, key: cp.random_prune(key, m, c)  # noqa: E731
    masks, target = _schedule_run(rule)
    for m, d in zip(jax.tree_util.tree_leaves(masks), jax.tree_util.tree_leaves(target)):
        assert int(m.sum()) == max(1, round(m.size * d))
    assert cp.sparsity_report(masks)["total"] == pytest.approx(0.9, abs=2e-3)


def test_random_prune_depends_on_key():
    params = net([(32, 32)])
    masks = cp.init_masks(params)
    counts = {"params": {"l0": {"kernel": jnp.int32(100), "bias": None}}}
    a = cp.random_prune(jax.random.PRNGKey(0), masks, counts)
    b = cp.random_prune(jax.random.PRNGKey(1), masks, counts)
    assert not np.array_equal(a["params"]["l0"]["kernel"], b["params"]["l0"]["kernel"])


def test_masked_weights_stay_zero_after_an_adam_step():
    params = net([(8, 8), (8, 2)])
    tx = optax.adam(1e-1)
    opt_state = tx.init(params)
    x = jax.random.normal(jax.random.PRNGKey(1), (16, 8))

    def loss(p):
        h = jnp.tanh(x @ p["params"]["l0"]["kernel"] + p["params"]["l0"]["bias"])
        return jnp.sum(jnp.square(h @ p["params"]["l1"]["kernel"] - 1.0))

    # a few dense steps fill Adam's moments, then half the weights are pruned
    for _ in range(3):
        updates, opt_state = tx.update(jax.grad(loss)(params), opt_state)
        params = optax.apply_updates(params, updates)
    masks = cp.magnitude_prune(params, cp.init_masks(params),
                               {"params": {"l0": {"kernel": jnp.int32(32), "bias": None},
                                           "l1": {"kernel": jnp.int32(8), "bias": None}}})
    params = cp.apply_masks(params, masks)
    updates, opt_state = tx.update(jax.grad(lambda p: loss(cp.apply_masks(p, masks)))(params), opt_state)
    unmasked = optax.apply_updates(params, updates)
    pruned = np.asarray(masks["params"]["l0"]["kernel"]) == 0
    assert np.any(np.asarray(unmasked["params"]["l0"]["kernel"])[pruned] != 0)  # Adam's momentum moves them
    stepped = cp.apply_masks(unmasked, masks)
    for name, m in cp.named_kernels(masks).items():
        w = np.asarray(cp.named_kernels(stepped)[name])
        assert np.all(w[np.asarray(m) == 0] == 0.0)


def test_sparsity_report_counts_kernels_only():
    masks = {"a": {"kernel": jnp.array([[1.0, 0.0], [0.0, 0.0]]), "bias": None},
             "b": {"kernel": jnp.ones((2, 2)), "bias": None}}
    report = cp.sparsity_report(masks)
    assert report["a/kernel"] == 0.75 and report["b/kernel"] == 0.0
    assert report["total"] == pytest.approx(3 / 8)


# --- DWR (Eq. 4) ----------------------------------------------------------------------


def _pruned_layer(shape=(64, 32), density=0.3, seed=0):
    w = 0.3 + 2.0 * jax.random.normal(jax.random.PRNGKey(seed), shape)
    m = (jax.random.uniform(jax.random.PRNGKey(seed + 1), shape) < density).astype(jnp.float32)
    return w * m, m


def test_dwr_standardizes_unpruned_weights_and_keeps_zeros():
    w, m = _pruned_layer()
    alive = np.asarray(m) > 0
    out = np.asarray(cp.dwr_kernel(w, m, eps=1e-8, gain="none"))
    assert np.all(out[~alive] == 0.0)
    assert out[alive].mean() == pytest.approx(0.0, abs=1e-5)
    assert out[alive].std() == pytest.approx(1.0, rel=1e-4)


def test_dwr_fan_in_gain_gives_init_scale_at_effective_fan_in():
    w, m = _pruned_layer()
    alive = np.asarray(m) > 0
    out = np.asarray(cp.dwr_kernel(w, m, eps=1e-8, gain="fan-in"))
    effective_fan_in = alive.sum() / w.shape[-1]  # density * fan_in
    assert out[alive].std() == pytest.approx(1.0 / math.sqrt(effective_fan_in), rel=1e-4)


def test_dwr_gradient_flows_through_its_statistics():
    w, m = _pruned_layer()
    target = jax.random.normal(jax.random.PRNGKey(5), w.shape)
    g = jax.grad(lambda w: jnp.sum(cp.dwr_kernel(w, m, 1e-8, "none") * target))(w)
    g = np.asarray(g)
    assert np.all(g[np.asarray(m) == 0] == 0.0)
    # the output does not change when w is scaled or shifted on the unpruned entries, so the
    # gradient is orthogonal to w and sums to 0 there; a straight-through gradient would not be
    alive = np.asarray(m) > 0
    assert abs(float(np.sum(g * np.asarray(w)))) < 1e-3 * np.abs(g).sum()
    assert abs(float(g[alive].sum())) < 1e-3 * np.abs(g).sum()


@pytest.mark.parametrize("use_dwr", [True, False])
def test_used_weights_on_masked_params_skips_masking_with_same_values_and_gradients(use_dwr):
    params = net([(12, 32), (32, 32), (32, 2)])
    masks = cp.init_masks(params)
    masks = cp.random_prune(jax.random.PRNGKey(3), masks, cp.map_kernels(lambda m: jnp.int32(m.size // 4), masks))
    params = cp.apply_masks(params, masks)  # the scripts' invariant: raw weights are 0 where masks are
    x = jax.random.normal(jax.random.PRNGKey(4), (5, 12))

    def loss(p, masked):
        used = cp.used_weights(p, masks, use_dwr, 1e-5, "fan-in", ("l2",), masked=masked)
        h = x
        for name in ("l0", "l1", "l2"):
            h = jnp.tanh(h @ used["params"][name]["kernel"] + used["params"][name]["bias"])
        return jnp.sum(h ** 2), used

    (l_ref, used_ref), g_ref = jax.value_and_grad(lambda p: loss(p, False), has_aux=True)(params)
    (l_new, used_new), g_new = jax.value_and_grad(lambda p: loss(p, True), has_aux=True)(params)
    assert float(l_new) == pytest.approx(float(l_ref), rel=1e-6)
    for u_ref, u_new in zip(jax.tree_util.tree_leaves(used_ref), jax.tree_util.tree_leaves(used_new)):
        np.testing.assert_allclose(np.asarray(u_new), np.asarray(u_ref), rtol=1e-6, atol=1e-7)
    # on unpruned entries the gradients agree, so a masked optimizer step is the same
    for a, b in zip(*(jax.tree_util.tree_leaves(cp.apply_masks(g, masks)) for g in (g_ref, g_new))):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)


def test_dwr_tree_skips_excluded_heads_and_biases():
    params = net([(8, 16), (16, 2)])
    masks = cp.init_masks(params)
    out = cp.dwr(params, masks, 1e-5, "none", exclude=("l1",))
    np.testing.assert_array_equal(out["params"]["l1"]["kernel"], params["params"]["l1"]["kernel"])
    np.testing.assert_array_equal(out["params"]["l0"]["bias"], params["params"]["l0"]["bias"])
    assert float(jnp.std(out["params"]["l0"]["kernel"])) == pytest.approx(1.0, rel=1e-3)


# --- Plasticity metrics ---------------------------------------------------------------


def test_weight_shrinkage_ratio_on_known_arrays():
    old = jnp.array([1.0, -2.0, 0.5, 0.0, 3.0])
    new = jnp.array([0.5, 2.5, -0.1, 0.0, -2.9])  # shrank: 1.0, 0.5, 3.0; grew: -2; equal: 0
    assert pl.weight_shrinkage_ratio(new, old) == pytest.approx(3 / 5)


def test_layer_and_model_wsr():
    old = {"params": {"a": {"kernel": jnp.ones((2, 2)), "bias": jnp.ones(2)},
                      "b": {"kernel": jnp.ones((2, 1)), "bias": jnp.ones(1)}}}
    new = {"params": {"a": {"kernel": jnp.array([[0.5, 2.0], [2.0, 2.0]]), "bias": jnp.zeros(2)},
                      "b": {"kernel": jnp.array([[0.0], [0.1]]), "bias": jnp.zeros(1)}}}
    layers = pl.layer_wsr(new, old)
    assert layers == {"a/kernel": 0.25, "b/kernel": 1.0}
    assert pl.model_wsr(layers) == pytest.approx(1.25)
    twins = {"qf1/a": 0.2, "qf1/b": 0.4, "qf2/a": 0.6, "qf2/b": 0.8}
    assert pl.model_wsr(twins, members=("qf1", "qf2")) == pytest.approx((0.6 + 1.4) / 2)


def test_overlap_coefficient_on_known_sets():
    x = np.array([1, 1, 1, 0, 0, 0], bool)
    y = np.array([0, 1, 1, 1, 1, 0], bool)
    assert pl.overlap_coefficient(x, y) == pytest.approx(2 / 3)
    assert pl.overlap_coefficient(x, x) == 1.0
    assert pl.overlap_coefficient(x, np.zeros(6, bool)) == 0.0


# --- Dynamic sparse training (SET, RigL) ----------------------------------------------


def test_cosine_drop_fraction():
    assert cp.cosine_drop_fraction(0, 0.5, 1000) == pytest.approx(0.5)
    assert cp.cosine_drop_fraction(500, 0.5, 1000) == pytest.approx(0.25)
    # a quarter of the way: 0.25 * (1 + cos(pi/4)) = 0.4268; a linear decay would give 0.375
    assert cp.cosine_drop_fraction(250, 0.5, 1000) == pytest.approx(0.25 * (1 + math.sqrt(0.5)))
    assert cp.cosine_drop_fraction(1000, 0.5, 1000) == 0.0
    assert cp.cosine_drop_fraction(5000, 0.5, 1000) == 0.0


def _sparse_start(seed=0, n_alive=30):
    params = {"k": jax.random.normal(jax.random.PRNGKey(seed), (10, 8)), "b": jnp.ones(8)}
    masks = cp.random_masks(jax.random.PRNGKey(seed + 1), params, {"k": jnp.int32(n_alive), "b": None})
    return cp.apply_masks(params, masks), masks


def test_set_changes_topology_and_keeps_the_count():
    params, masks = _sparse_start()
    new, grown = cp.set_update(jax.random.PRNGKey(7), params, masks, 0.5)
    old_k, new_k, grown_k = (np.asarray(t["k"]) for t in (masks, new, grown))
    assert new_k.sum() == old_k.sum() == 30
    assert grown_k.sum() == 15 and np.all(new_k[grown_k > 0] == 1)
    assert not np.array_equal(old_k, new_k)
    # the 15 kept weights are the largest magnitudes among the old survivors
    kept = (new_k > 0) & (grown_k == 0)
    alive_mags = np.sort(np.abs(np.asarray(params["k"]))[old_k > 0])[::-1]
    np.testing.assert_allclose(np.sort(np.abs(np.asarray(params["k"]))[kept])[::-1], alive_mags[:15])
    assert new["b"] is None and grown["b"] is None


def test_rigl_grows_at_the_largest_dense_gradients():
    w = jnp.array([[3.0, 0.0, 0.0], [0.1, 2.0, 0.0]])
    masks = {"k": jnp.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])}
    grads = {"k": jnp.array([[9.0, 0.5, -4.0], [0.0, 0.0, 1.0]])}
    new, grown = cp.rigl_update({"k": w}, masks, grads, 1 / 3)  # drop 1 of 3: the 0.1
    np.testing.assert_array_equal(new["k"], [[1, 0, 1], [0, 1, 0]])  # grown where |g| = 4
    np.testing.assert_array_equal(grown["k"], [[0, 0, 1], [0, 0, 0]])


def test_grown_weights_restart_from_zero_with_zeroed_adam_moments():
    params, masks = _sparse_start()
    tx = optax.adam(1e-3)
    opt_state = jax.tree_util.tree_map(lambda x: x + 1.0, tx.init(params))  # nonzero moments everywhere
    params = jax.tree_util.tree_map(lambda p: p + 5.0, params)  # nonzero weights everywhere
    new, grown = cp.set_update(jax.random.PRNGKey(3), params, masks, 0.5)
    keep = cp.restart_multipliers(params, new, grown)
    restarted = jax.tree_util.tree_map(jnp.multiply, params, keep)
    opt_state = cp.restart_moments(tx, opt_state, keep)
    g = np.asarray(grown["k"]) > 0
    kept = (np.asarray(new["k"]) > 0) & ~g
    for tree in (restarted, opt_state[0].mu, opt_state[0].nu):
        k = np.asarray(tree["k"])
        assert np.all(k[g] == 0.0) and np.all(k[np.asarray(new["k"]) == 0] == 0.0) and np.all(k[kept] != 0.0)
        assert np.all(np.asarray(tree["b"]) != 0.0)  # biases untouched


# --- The field's plasticity metrics, on hand-made examples worked out by hand ----------------------
def layer_with_two_dead_units():
    """Units' mean |activation| over the batch: 0, 0, 0.04, 7.96; the layer's mean of those is 2.0,
    so the scores are 0, 0, 0.02, 3.98: tau = 0 finds the two dead units, tau = 0.025 also unit 2
    (whose unnormalized 0.04 is above tau)."""
    return jnp.array([[0.0, 0.0, -0.02, 7.96],
                      [0.0, 0.0, 0.06, 7.96]])


def test_dormant_ratio_of_a_layer_with_two_dead_units():
    layer = layer_with_two_dead_units()
    np.testing.assert_allclose(pl.unit_scores(layer), [0.0, 0.0, 0.02, 3.98], rtol=1e-6)
    assert float(pl.dormant_ratio(layer, 0.0)) == 0.5
    assert float(pl.dormant_ratio(layer, 0.025)) == 0.75
    assert float(pl.dormant_ratio(jnp.zeros((3, 4)), 0.0)) == 1.0  # an all-zero layer is all dormant, not NaN


def test_dormant_ratio_of_a_conv_layer_averages_over_positions():
    """(batch, h, w, channels): a channel is a unit; its positions count like batch rows."""
    conv = jnp.zeros((2, 3, 3, 4)).at[:, 0, 0, :].set(layer_with_two_dead_units())
    assert float(pl.dormant_ratio(conv, 0.0)) == 0.5 and float(pl.dormant_ratio(conv, 0.025)) == 0.75


def known_features(singular_values, rows=6, seed=0):
    """A (rows, len(s)) matrix U diag(s) V^T with random orthogonal U and V: its singular values are s."""
    rng = np.random.default_rng(seed)
    u = np.linalg.qr(rng.standard_normal((rows, len(singular_values))))[0]
    v = np.linalg.qr(rng.standard_normal((len(singular_values),) * 2))[0]
    return jnp.asarray(u @ np.diag(singular_values) @ v.T, jnp.float32)


def test_stable_and_effective_rank_of_matrices_of_known_spectrum():
    # s = (3, 1, 0, 0): partial sums 0.75, 1.0 of the total; srank_0.01 = 2, srank_0.3 = 1;
    # p = (0.75, 0.25): erank = exp(-(0.75 ln 0.75 + 0.25 ln 0.25)) = exp(0.5623) = 1.7548
    phi = known_features([3.0, 1.0, 0.0, 0.0])
    assert int(pl.stable_rank(phi)) == 2 and int(pl.stable_rank(phi, delta=0.3)) == 1
    assert float(pl.effective_rank(phi)) == pytest.approx(1.7548, abs=1e-3)
    equal = known_features([2.0, 2.0, 2.0, 0.0])  # rank 3, a flat spectrum: both ranks are 3
    assert int(pl.stable_rank(equal)) == 3 and float(pl.effective_rank(equal)) == pytest.approx(3.0, abs=1e-3)
    assert int(pl.stable_rank(jnp.zeros((5, 4)))) == 0 and float(pl.effective_rank(jnp.zeros((5, 4)))) == 0.0


def test_activation_metrics_pool_the_members_and_name_the_tags():
    """Twin critics: member 1 has the two dead units of four, member 2 none: 2 of 8 units."""
    dead = layer_with_two_dead_units()
    alive = jnp.array([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 4.0]])
    feats = jnp.array([[3.0, 4.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])  # row norms 5 and 0
    out = pl.activation_metrics([{"fc1": dead, "fc2": feats}, {"fc1": alive, "fc2": feats}], "critic")
    assert float(out["plasticity/dormant_tau0_critic/fc1"]) == 2 / 8
    assert float(out["plasticity/dormant_tau0.025_critic/fc1"]) == 3 / 8
    # feats: units 3 and 4 never fire in either member: 4 of 8 in fc2; the network: (2 + 4) of 16
    assert float(out["plasticity/dormant_tau0_critic/fc2"]) == 4 / 8
    assert float(out["plasticity/dormant_tau0_critic"]) == 6 / 16
    assert float(out["plasticity/feature_norm_critic"]) == pytest.approx(2.5)
    assert float(out["plasticity/srank_critic"]) == 1.0  # feats has one nonzero singular value


def test_growing_fraction_counts_the_unpruned_weights_that_grew():
    old = {"params": {"fc": {"kernel": jnp.array([[1.0, -2.0], [0.5, 0.0]]), "bias": jnp.array([9.0, 9.0])}}}
    new = {"params": {"fc": {"kernel": jnp.array([[-1.5, 1.0], [0.5, 0.0]]), "bias": jnp.array([0.0, 0.0])}}}
    # grew: 1 -> -1.5 only; shrank: -2 -> 1; unchanged: 0.5, and the pruned 0 -> 0
    masks = {"params": {"fc": {"kernel": jnp.array([[1.0, 1.0], [1.0, 0.0]]), "bias": None}}}
    assert pl.growing_fraction(new, old, masks) == pytest.approx(1 / 3)
    dense = jax.tree_util.tree_map(lambda _: None, old)  # no masks: every kernel weight counts (biases never)
    assert pl.growing_fraction(new, old, dense) == pytest.approx(1 / 4)
