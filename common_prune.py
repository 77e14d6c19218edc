"""Pruning, DWR and the plasticity metrics, the one module `plad_sac_jax.py` and `plad_dqn_jax.py`
share (and `wsr_probe.py` reads its metrics from).

A *mask tree* has the structure of a parameter tree: a 0/1 array (same shape and dtype as the
weight) for each prunable kernel, `None` for every leaf that is never pruned (biases, scalars,
LayerNorm scales). Kernels are the leaves with `ndim > 1`: dense `(in, out)` and conv
`(h, w, in, out)` weights. The mask rules and DWR are pure JAX functions over such trees, jittable;
the rest is said where it is defined.

Contents, each the one definition the project uses:
- sparsity distributions: `erk_densities` (Evci et al. 2020), `uniform_densities`;
- the polynomial schedule of Zhu & Gupta (2017): `polynomial_sparsity`, `is_prune_step`,
  `target_counts`; and `resolve_schedule`, the two scripts' shared check and defaults of its flags,
  and `check_run_flags`, their shared check that a run can train at all (plain Python, ValueError);
- mask rules: `topk_mask`, `magnitude_prune`, `random_prune`, `random_masks`;
- dynamic sparse training (SET, RigL, RLx2; only the SAC script uses them): `cosine_drop_fraction`,
  `drop_and_grow`, `set_update`, `rigl_update`, `restart_multipliers`, and `restart_moments`,
  which zeroes an optax optimizer's per-weight moments;
- `apply_masks`; `sparsity_report` (host floats, for logging); `forward_flops` (the FLOPs count);
- dynamic weight rescaling, Eq. 4 of the PlaD paper: `dwr_kernel`, `dwr`, `used_weights`;
- the plasticity metrics of Section 4 (host floats, measured every k steps): `weight_shrinkage_ratio`
  (Eq. 2), `layer_wsr`, `model_wsr`, `shrinking_set`, `overlap_coefficient`.
"""

import dataclasses
import math
from typing import Any, Dict, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

PyTree = Any


def _is_none(x) -> bool:
    return x is None


def is_prunable(leaf) -> bool:
    """Kernels (ndim > 1) are pruned; biases and scalars never are."""
    return getattr(leaf, "ndim", 0) > 1


def layer_name(path) -> str:
    """'Dense_0/kernel' for the path params['params']['Dense_0']['kernel']."""
    keys = [str(getattr(k, "key", getattr(k, "idx", k))) for k in path]
    return "/".join(k for k in keys if k != "params")


def named_kernels(tree: PyTree) -> Dict[str, Any]:
    """The prunable leaves of a parameter (or mask) tree, by layer name, in tree order."""
    leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=_is_none)[0]
    return {layer_name(p): x for p, x in leaves if x is not None and is_prunable(x)}


def map_kernels(fn, masks: PyTree, *trees: PyTree) -> PyTree:
    """tree_map `fn(mask, *leaves)` over the masked kernels; None where the mask is None."""
    return jax.tree_util.tree_map(lambda m, *xs: None if m is None else fn(m, *xs), masks, *trees, is_leaf=_is_none)


def init_masks(params: PyTree) -> PyTree:
    """All-ones masks for every kernel, None for everything else (dense start)."""
    return jax.tree_util.tree_map(lambda x: jnp.ones_like(x) if is_prunable(x) else None, params)


# --- Sparsity distributions ---------------------------------------------------------


def erk_densities_from_shapes(shapes: Sequence[Sequence[int]], sparsity: float) -> list:
    """Erdos-Renyi-Kernel densities (Evci et al. 2020, App. A), as Jaxpruner computes them.

    A layer's density is `eps * sum(shape) / prod(shape)`, one `eps` for the whole network,
    solved so that the network keeps `(1 - sparsity)` of its kernel weights. When a layer's
    density would exceed 1 it is made dense, and the budget is solved again without it.
    """
    if sparsity <= 0.0:
        return [1.0] * len(shapes)
    n = [math.prod(s) for s in shapes]
    raw = [sum(s) / math.prod(s) for s in shapes]
    dense: set = set()
    while True:
        rhs, divisor = 0.0, 0.0
        for i in range(len(shapes)):
            n_zeros = math.floor(sparsity * n[i])
            if i in dense:
                rhs -= n_zeros  # a dense layer's share of zeros is taken from the others
            else:
                rhs += n[i] - n_zeros
                divisor += raw[i] * n[i]
        if divisor == 0.0:  # every layer dense: nothing left to prune
            return [1.0] * len(shapes)
        eps = rhs / divisor
        max_raw = max(raw[i] for i in range(len(shapes)) if i not in dense)
        if eps * max_raw <= 1.0:
            return [1.0 if i in dense else eps * raw[i] for i in range(len(shapes))]
        dense |= {i for i in range(len(shapes)) if i not in dense and raw[i] == max_raw}


def _densities_tree(params: PyTree, densities: list) -> PyTree:
    it = iter(densities)
    return jax.tree_util.tree_map(lambda x: next(it) if is_prunable(x) else None, params)


def erk_densities(params: PyTree, sparsity: float) -> PyTree:
    """Per-kernel ERK densities of one network's tree (None for unpruned leaves)."""
    shapes = [x.shape for x in jax.tree_util.tree_leaves(params) if is_prunable(x)]
    return _densities_tree(params, erk_densities_from_shapes(shapes, sparsity))


def uniform_densities(params: PyTree, sparsity: float) -> PyTree:
    """Every kernel at the same density `1 - sparsity`."""
    n_kernels = sum(1 for x in jax.tree_util.tree_leaves(params) if is_prunable(x))
    return _densities_tree(params, [1.0 - sparsity] * n_kernels)


SPARSITY_DISTRIBUTIONS = {"erk": erk_densities, "uniform": uniform_densities}


# --- Schedule -----------------------------------------------------------------------


def polynomial_sparsity(step: int, target: float, start: int, end: int) -> float:
    """Zhu & Gupta (2017): s_t = s_f * (1 - (1 - p)^3), p = (t - t0) / (t1 - t0) clipped
    to [0, 1]; 0 before `start`, `target` from `end` on."""
    p = min(max((step - start) / (end - start), 0.0), 1.0)
    return target * (1.0 - (1.0 - p) ** 3)


def is_prune_step(step: int, start: int, end: int, freq: int) -> bool:
    """Masks are updated every `freq` steps from `start` to `end`, and at `end` itself."""
    return start <= step <= end and ((step - start) % freq == 0 or step == end)


def last_prune_step(start: int, end: int, freq: int, horizon: int) -> Optional[int]:
    """The last step up to `horizon` (the steps a run's schedule clock reaches) at which `is_prune_step`
    updates the masks; None if the run ends before `start`."""
    if horizon < start:
        return None
    if horizon >= end:
        return end
    return start + (horizon - start) // freq * freq


def memory_reset_due(step: int, memory_reset: bool, interval: int, total_timesteps: int) -> bool:
    """PlaD's periodic memory reset (Section 5): the buffer is emptied every `interval` env steps,
    never at the run's last step."""
    return memory_reset and step % interval == 0 and step < total_timesteps


def resolve_schedule(prune_method: str, target_sparsity, total_timesteps: int, start, end, resumed: bool = False):
    """The pruning flags both scripts share, with their defaults: target 0.9 (0 for dense),
    schedule from 20% to 80% of the run. Bad values raise ValueError with a one-line message
    naming the flag (a `resumed` run's target is its own). Returns (target_sparsity, prune_start, prune_end)."""
    sparse = prune_method != "dense"
    target = (0.9 if sparse else 0.0) if target_sparsity is None else target_sparsity
    if not 0.0 <= target < 1.0:
        raise ValueError(f"--target-sparsity must be in [0, 1), got {target}")
    if not sparse and target != 0.0:
        raise ValueError(f"--prune-method dense takes no --target-sparsity (got {target}); use plad, magnitude or random to prune")
    if sparse and target == 0.0 and not resumed:  # (its mask updates would be no-ops: a dense run under a sparse method's name)
        raise ValueError(f"--target-sparsity 0 leaves --prune-method {prune_method} nothing to prune; use --prune-method dense "
                         f"(with --memory-reset and --dwr for PlaD's other parts)")
    start = int(0.2 * total_timesteps) if start is None else start
    end = int(0.8 * total_timesteps) if end is None else end
    if not 0 <= start < end <= total_timesteps:
        raise ValueError(f"--prune-start and --prune-end need 0 <= start < end <= --total-timesteps ({total_timesteps}), "
                         f"got {start} and {end}")
    return target, start, end


SEED_RANGE = 2**31  # --seed in [0, 2**31): numpy's global seed takes [0, 2**32), and the eval envs add 20000 at most


def changed_flags(args, names: Sequence[str]) -> list:
    """The flags among `names` (fields of the scripts' Args) whose value differs from the field's default, as
    a user spells them ("--prune-start"): the ones given. A check that refuses a flag the run would not use
    refuses these (one given at its default value changes nothing either way)."""
    defaults = {f.name: f.default for f in dataclasses.fields(args)}
    return [f"--{n.replace('_', '-')}" for n in names if getattr(args, n) != defaults[n]]


def flags_of_components_off(args, method: str, components: Dict[str, tuple]):
    """One line refusing the flags of a PlaD component that this run does not have (both scripts), or None.
    `components`: the component's name ("memory reset") -> (its switch "--memory-reset", whether it is on,
    the names of its fields in Args). Given (not at their defaults), such flags would change nothing."""
    for what, (switch, on, names) in components.items():
        given = changed_flags(args, names)
        if given and not on:
            one = len(given) == 1
            return (f"{', '.join(given)} {'sets' if one else 'set'} PlaD's {what}, which this run does not have "
                    f"(--prune-method {method} without {switch}); drop {'it' if one else 'them'} or add {switch}")
    return None


def check_run_flags(seed: int, total_timesteps: int, learning_starts: int, buffer_size: int, memory_reset: bool,
                    collection_after_reset: int, positive: Dict[str, float], periodic: Dict[str, int]) -> list:
    """The two scripts' shared check that a run can train at all (plain Python). Raises ValueError,
    one line naming the flags, for a seed that numpy refuses, a run that would never take a gradient
    step or a coefficient that cannot work (`positive`: flag name -> value that must be finite and
    > 0); returns warnings for periodic outputs (`periodic`: flag name -> frequency) that the run
    would never reach."""
    if not 0 <= seed < SEED_RANGE:
        raise ValueError(f"--seed must be in [0, {SEED_RANGE - 1}], got {seed}")
    for flag, value in positive.items():
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"--{flag} must be a finite number > 0, got {value}")
    if learning_starts >= total_timesteps:
        raise ValueError(f"--learning-starts ({learning_starts}) must be below --total-timesteps ({total_timesteps}): "
                         "no gradient step would ever happen")
    if learning_starts > buffer_size:
        raise ValueError(f"--learning-starts ({learning_starts}) must not exceed --buffer-size ({buffer_size}): the buffer "
                         "could never hold that many transitions, so no gradient step would ever happen")
    if memory_reset and collection_after_reset > buffer_size:
        raise ValueError(f"--collection-after-reset ({collection_after_reset}) must not exceed --buffer-size "
                         f"({buffer_size}): after the first memory reset no gradient step would ever happen")
    return [f"warning: --{flag} {freq} is beyond --total-timesteps {total_timesteps}: it never happens"
            for flag, freq in periodic.items() if freq > total_timesteps]


def target_counts(target_densities: PyTree, masks: PyTree, step: int, start: int, end: int) -> PyTree:
    """Weights each kernel keeps at `step`: every layer follows the polynomial schedule
    towards its own target density (as Jaxpruner schedules each layer's ERK sparsity), so
    the network's sparsity follows the same polynomial towards the network's target.
    Counts are int32 scalars, traced under jit, so a new count does not recompile."""

    def count(m, d):
        s = polynomial_sparsity(step, 1.0 - d, start, end)
        return jnp.int32(max(1, round(m.size * (1.0 - s))))

    return map_kernels(count, masks, target_densities)


# --- Mask rules ---------------------------------------------------------------------


def topk_mask(scores: jax.Array, k) -> jax.Array:
    """0/1 mask keeping exactly the `k` largest scores (ties broken by position).
    `k` may be a traced integer."""
    flat = scores.ravel()
    order = jnp.argsort(-flat, stable=True)
    ranks = jnp.zeros_like(order).at[order].set(jnp.arange(flat.size, dtype=order.dtype))
    return (ranks < k).reshape(scores.shape)


def _prune_by_scores(scores: PyTree, masks: PyTree, counts: PyTree) -> PyTree:
    """Keep the top-`count` scores among the surviving weights; a pruned weight is scored
    -inf and `count` is capped at the survivors, so it never comes back."""

    def rule(m, s, k):
        alive = m > 0
        k = jnp.minimum(k, alive.sum())
        return topk_mask(jnp.where(alive, s, -jnp.inf), k).astype(m.dtype)

    return map_kernels(rule, masks, scores, counts)


def magnitude_prune(params: PyTree, masks: PyTree, counts: PyTree) -> PyTree:
    """Magnitude pruning (Han et al. 2015): drop the smallest |w| among surviving weights."""
    scores = jax.tree_util.tree_map(jnp.abs, params)
    return _prune_by_scores(scores, masks, counts)


def _uniform_scores(key: jax.Array, masks: PyTree) -> PyTree:
    leaves, treedef = jax.tree_util.tree_flatten(masks, is_leaf=_is_none)
    keys = iter(jax.random.split(key, len(leaves)))
    return jax.tree_util.tree_unflatten(
        treedef, [None if m is None else jax.random.uniform(next(keys), m.shape) for m in leaves]
    )


def random_prune(key: jax.Array, masks: PyTree, counts: PyTree) -> PyTree:
    """Random pruning: drop uniformly chosen surviving weights."""
    return _prune_by_scores(_uniform_scores(key, masks), masks, counts)


# The dense-to-sparse prune rules of both scripts' --prune-method: PlaD's pruning step (Section 5) and
# its baselines Magnitude and Random. A rule maps (key, raw weights, masks, kept counts) to new masks;
# pruned weights stay pruned. A method without an entry here is not dense-to-sparse.
PRUNE_RULES = {
    "plad": lambda key, params, masks, counts: magnitude_prune(params, masks, counts),
    "magnitude": lambda key, params, masks, counts: magnitude_prune(params, masks, counts),
    "random": lambda key, params, masks, counts: random_prune(key, masks, counts),
}


def random_masks(key: jax.Array, params: PyTree, counts: PyTree) -> PyTree:
    """Masks with `counts` weights per kernel at uniformly random positions: the sparse
    start of the sparse-to-sparse methods (static sparse, SET, RigL)."""
    return random_prune(key, init_masks(params), counts)


# --- Topology updates of dynamic sparse training (SET, RigL) -------------------------


def cosine_drop_fraction(step: int, initial: float, end: int) -> float:
    """Evci et al. 2020: f_t = f_0 / 2 * (1 + cos(pi * t / T_end)), and 0 from T_end on."""
    if step >= end:
        return 0.0
    return initial * 0.5 * (1.0 + math.cos(math.pi * step / end))


def drop_and_grow(masks: PyTree, drop_scores: PyTree, grow_scores: PyTree, drop_fraction):
    """One topology update, per kernel: drop the round(f * n_alive) surviving weights with
    the lowest drop score, then grow as many among the positions not kept (just-dropped
    ones included), highest grow score first. The number of active weights is unchanged.
    Returns (new masks, grown): grown marks the weights that start again from 0."""

    def rule(m, drop_s, grow_s):
        alive = m > 0
        n_alive = alive.sum()
        n_drop = jnp.round(drop_fraction * n_alive).astype(n_alive.dtype)
        keep = topk_mask(jnp.where(alive, drop_s, -jnp.inf), n_alive - n_drop)
        grow = topk_mask(jnp.where(keep, -jnp.inf, grow_s), n_drop)
        return (keep | grow).astype(m.dtype), grow.astype(m.dtype)

    pairs = map_kernels(rule, masks, drop_scores, grow_scores)
    is_pair = lambda x: x is None or isinstance(x, tuple)  # noqa: E731
    pick = lambda i: jax.tree_util.tree_map(lambda x: None if x is None else x[i], pairs, is_leaf=is_pair)  # noqa: E731
    return pick(0), pick(1)


def set_update(key: jax.Array, params: PyTree, masks: PyTree, drop_fraction):
    """SET (Mocanu et al. 2018): drop the smallest |w|, grow at random positions."""
    return drop_and_grow(masks, jax.tree_util.tree_map(jnp.abs, params), _uniform_scores(key, masks), drop_fraction)


def rigl_update(params: PyTree, masks: PyTree, dense_grads: PyTree, drop_fraction):
    """RigL (Evci et al. 2020): drop the smallest |w|, grow where the dense gradient's
    magnitude is largest."""
    abs_ = lambda t: jax.tree_util.tree_map(jnp.abs, t)  # noqa: E731
    return drop_and_grow(masks, abs_(params), abs_(dense_grads), drop_fraction)


def restart_multipliers(params: PyTree, new_masks: PyTree, grown: PyTree) -> PyTree:
    """0/1 multipliers over a whole parameter tree after a topology update: 0 at dropped and
    at grown weights (a grown weight starts from 0), 1 at kept weights and unmasked leaves."""
    return jax.tree_util.tree_map(
        lambda m, g, p: jnp.ones_like(p) if m is None else m * (1 - g), new_masks, grown, params, is_leaf=_is_none
    )


def restart_moments(optimizer, opt_state, multipliers: PyTree):
    """Zero the optimizer's per-weight statistics (Adam's mu and nu) where `multipliers` is 0,
    so grown weights start with fresh moments."""
    return optax.tree_utils.tree_map_params(optimizer, lambda v, k: v * k.astype(v.dtype), opt_state, multipliers)


def apply_masks(params: PyTree, masks: PyTree) -> PyTree:
    """Eq. 3: a = h * gamma for every masked kernel; other leaves unchanged."""
    return jax.tree_util.tree_map(lambda m, w: w if m is None else w * m, masks, params, is_leaf=_is_none)


def sparsity_report(masks: PyTree) -> Dict[str, float]:
    """Sparsity of each masked kernel by layer name, and of all kernels together
    under the key 'total' (biases are never counted)."""
    kernels = named_kernels(masks)
    zeros = {name: float(m.size - np.asarray(m).sum()) for name, m in kernels.items()}
    report = {name: zeros[name] / m.size for name, m in kernels.items()}
    total = sum(m.size for m in kernels.values())
    report["total"] = sum(zeros.values()) / total if total else 0.0
    return report


def weight_sparsity(params: PyTree) -> float:
    """Fraction of zero kernel weights in saved weights (a model file: no masks beside it)."""
    return sparsity_report(jax.tree_util.tree_map(lambda x: np.asarray(x) != 0, params))["total"]


def forward_flops(params: PyTree, masks: PyTree = None, positions: Optional[Dict[str, int]] = None) -> int:
    """FLOPs of one input's forward pass through a network's kernels: a multiply and an add for each
    weight it computes with, pruned weights skipped, as the sparse-training papers count them (RigL,
    Evci et al. 2020, App. H; RLx2): biases, activations and normalizations are left out. A dense
    kernel's weight is used once per input; a conv kernel's once per output position, which
    `positions` gives (kernel name, as `named_kernels` has it -> output height x width); a conv
    kernel without it is refused."""
    kept, positions = named_kernels(masks), positions or {}
    total = 0
    for name, kernel in named_kernels(params).items():
        uses = 1 if kernel.ndim == 2 else positions.get(name)
        if uses is None:
            raise ValueError(f"forward_flops: {name} has shape {tuple(kernel.shape)}, a conv kernel: give its output "
                             "positions")
        total += uses * (int(np.asarray(kept[name]).sum()) if name in kept else int(kernel.size))
    return 2 * total


# --- Dynamic weight rescaling (Eq. 4) -----------------------------------------------


def dwr_kernel(w: jax.Array, mask: jax.Array, eps: float, gain: str = "fan-in", masked: bool = False) -> jax.Array:
    """Eq. 4: standardize a layer's unpruned weights, a_hat = (a - mu) / sqrt(sigma^2 + eps),
    with mu and sigma over the unpruned entries only; pruned entries are exactly 0.

    gain "none" is Eq. 4 as printed (unit variance). gain "fan-in" multiplies by
    1 / sqrt(density * fan_in), so the layer keeps the scale of a LeCun-normal init at its
    effective fan-in (see the README's implementation notes). `masked=True` promises that `w`
    is already 0 wherever `mask` is (as the training scripts keep it after every step) and
    skips the masking of the input; the output is the same, and so is the gradient on
    unpruned entries (on pruned ones it is then not 0, but no update ever reaches them)."""
    if gain not in ("fan-in", "none"):
        raise ValueError(f"unknown DWR gain {gain!r}; allowed: fan-in, none")
    # one pass of reductions (sum, sum of squares) and one elementwise pass: this runs in every
    # forward, and the number of passes over the kernel, not FLOPs, is its cost on a CPU
    a = w if masked else w * mask
    n_alive = mask.sum()
    mu = a.sum() / n_alive
    var = jnp.maximum(jnp.square(a).sum() / n_alive - jnp.square(mu), 0.0)
    scale = jax.lax.rsqrt(var + eps)
    if gain == "fan-in":  # density * fan_in = active weights per output unit (kernels end in the output axis)
        scale = scale * jax.lax.rsqrt(n_alive / w.shape[-1])
    return (a - mu) * (scale * mask)


def dwr(params: PyTree, masks: PyTree, eps: float, gain: str = "fan-in", exclude: Sequence[str] = (),
        masked: bool = False) -> PyTree:
    """DWR over a tree: every masked kernel whose layer name does not start with one of
    `exclude` is rescaled by `dwr_kernel`; excluded kernels are only masked (Eq. 3), or left as
    they are with `masked=True` (see `dwr_kernel`)."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(masks, is_leaf=_is_none)
    skip = [m is None or layer_name(p).startswith(tuple(exclude)) for p, m in leaves]
    flat_params = treedef.flatten_up_to(params)
    out = []
    for (path, m), w, s in zip(leaves, flat_params, skip):
        if m is None:
            out.append(w)
        elif s:
            out.append(w if masked else w * m)
        else:
            out.append(dwr_kernel(w, m, eps, gain, masked))
    return jax.tree_util.tree_unflatten(treedef, out)


def used_weights(params: PyTree, masks: PyTree, use_dwr: bool, eps: float, gain: str, exclude: Sequence[str],
                 masked: bool = False) -> PyTree:
    """The weights a network computes with: masked (Eq. 3) and, with DWR, rescaled (Eq. 4).
    As a reparameterization: gradients flow through DWR's mean and variance into `params`.
    `masked=True`: `params` are already 0 wherever `masks` are, so masking is not repeated
    (the forward of a sparse network without DWR is then the plain forward)."""
    if use_dwr:
        return dwr(params, masks, eps, gain, exclude, masked)
    return params if masked else apply_masks(params, masks)


# --- Plasticity metrics (Section 4) -------------------------------------------------


def shrinking_weights(new: jax.Array, old: jax.Array) -> jax.Array:
    """The weights whose magnitude decreased from `old` to `new` (the indicator of Eq. 2)."""
    return jnp.abs(new) < jnp.abs(old)


def shrinking_set(new_params: PyTree, old_params: PyTree) -> np.ndarray:
    """The shrinking weights of all of a network's kernels, flattened into one boolean array
    (the set whose overlap coefficient App. A follows)."""
    new_k, old_k = named_kernels(new_params), named_kernels(old_params)
    return np.concatenate([np.asarray(shrinking_weights(new_k[n], old_k[n])).ravel() for n in new_k])


def weight_shrinkage_ratio(new: jax.Array, old: jax.Array) -> float:
    """Eq. 2: the fraction of a layer's N^l weights whose magnitude decreased from the
    checkpoint t - k (`old`) to step t (`new`). Applied to gradients in place of weights it
    is the gradient shrinkage ratio of Appendix A."""
    return float(jnp.mean(shrinking_weights(new, old)))


def layer_wsr(new_params: PyTree, old_params: PyTree) -> Dict[str, float]:
    """Eq. 2 for every kernel of a network, by layer name."""
    new_k, old_k = named_kernels(new_params), named_kernels(old_params)
    return {name: weight_shrinkage_ratio(new_k[name], old_k[name]) for name in new_k}


def model_wsr(layer_values: Dict[str, float], members: Sequence[str] = ()) -> float:
    """The model's WSR, the paper's sum of Eq. 2 over the layers (Section 4.1). With `members`
    (layer-name prefixes of an ensemble, e.g. twin critics "qf1", "qf2"): each member's sum,
    averaged over the members, so an ensemble reads on the scale of one network."""
    if members:
        return float(np.mean([model_wsr({k: v for k, v in layer_values.items() if k.startswith(m)}) for m in members]))
    return float(sum(layer_values.values()))


def overlap_coefficient(x: jax.Array, y: jax.Array) -> float:
    """|X & Y| / min(|X|, |Y|) of two sets given as boolean arrays (App. A, footnote 1);
    0 when either set is empty."""
    x, y = np.asarray(x, bool), np.asarray(y, bool)
    smaller = min(x.sum(), y.sum())
    return float((x & y).sum() / smaller) if smaller else 0.0


# --- The field's plasticity metrics (beside Section 4's) -------------------------------
# Each network's metrics on a batch, logged as plasticity/{metric}_{net}[/{layer}] (`plasticity_tag`).
# Definitions and sources: docs/implementation-notes.md, "Plasticity metrics".

DORMANT_TAUS = (0.025, 0.0)  # Plasticine's tau, and tau = 0: units that never fire on the batch
SRANK_DELTA = 0.01  # Kumar et al. (2021)


def plasticity_tag(metric: str, net: str, layer: str = "") -> str:
    """The one naming of the plasticity scalars: plasticity/{metric}_{net}, per layer .../{layer}."""
    return f"plasticity/{metric}_{net}" + (f"/{layer}" if layer else "")


NETWORKS = ("actor", "critic", "q_network")  # the networks the two scripts measure


def split_plasticity_tag(tag: str):
    """(metric, net, layer) of a `plasticity_tag` (layer "" for the network's own value); None for a
    tag of another form (Section 4's wsr_*, policy_distance, ...)."""
    if not tag.startswith("plasticity/"):
        return None
    head, _, layer = tag[len("plasticity/"):].partition("/")
    for net in NETWORKS:
        if head.endswith(f"_{net}"):
            return head[:-len(net) - 1], net, layer
    return None


def dormant_tag(tau: float) -> str:
    return f"dormant_tau{tau:g}"


def unit_scores(activations: jax.Array) -> jax.Array:
    """ReDo (Sokar et al. 2023, Def. 3.1): each unit's mean |activation| over the batch (and, for a
    conv layer, its positions), divided by the layer's mean of that over its units. The last axis
    indexes the units; ReDo's 1e-9 keeps an all-zero layer finite (every unit then scores 0)."""
    score = jnp.mean(jnp.abs(activations), axis=tuple(range(activations.ndim - 1)))
    return score / (jnp.mean(score) + 1e-9)


def dormant_ratio(activations: jax.Array, tau: float) -> jax.Array:
    """The fraction of a layer's units that are tau-dormant (score <= tau, `unit_scores`)."""
    return jnp.mean(unit_scores(activations) <= tau)


def stable_rank(features: jax.Array, delta: float = SRANK_DELTA) -> jax.Array:
    """srank_delta of Kumar et al. (2021): the fewest singular values of the (batch, features)
    matrix whose sum reaches 1 - delta of the sum of all; 0 for a zero matrix. (Not the
    ||F||_F^2 / ||F||_2^2 that some code also calls stable rank.)"""
    s = jnp.linalg.svd(features, compute_uv=False)
    total = jnp.sum(s)
    below = jnp.sum(jnp.cumsum(s) < (1.0 - delta) * total)  # singular values still short of 1 - delta
    return jnp.where(total > 0, below + 1, 0)


def effective_rank(features: jax.Array) -> jax.Array:
    """Roy & Vetterli (2007): exp of the entropy of the normalized singular values p_i = s_i / sum s
    (0 log 0 = 0); 0 for a zero matrix."""
    s = jnp.linalg.svd(features, compute_uv=False)
    total = jnp.sum(s)
    p = s / jnp.where(total > 0, total, 1.0)
    entropy = -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0))
    return jnp.where(total > 0, jnp.exp(entropy), 0.0)


def feature_norm(features: jax.Array) -> jax.Array:
    """The mean over the batch of each row's L2 norm."""
    return jnp.mean(jnp.linalg.norm(features, axis=-1))


def activation_metrics(members: Sequence[Dict[str, jax.Array]], net: str) -> Dict[str, jax.Array]:
    """The activation-based metrics of one network, by tag. `members`: for each member of an
    ensemble (one dict for a single network; the twin critics give two), its hidden layers'
    outputs after the activation, by layer name, in order; the last layer's outputs are the
    features. The network's dormant ratio pools every hidden unit of every member; the per-layer
    ratios pool the members; the ranks and the feature norm are averaged over the members.
    Jittable."""
    out = {}
    layers = list(members[0])
    for tau in DORMANT_TAUS:
        metric = dormant_tag(tau)
        dormant = {name: jnp.stack([jnp.sum(unit_scores(m[name]) <= tau) for m in members]).sum() for name in layers}
        units = {name: sum(m[name].shape[-1] for m in members) for name in layers}
        out[plasticity_tag(metric, net)] = sum(dormant.values()) / sum(units.values())
        for name in layers:
            out[plasticity_tag(metric, net, name)] = dormant[name] / units[name]
    features = [m[layers[-1]].reshape(m[layers[-1]].shape[0], -1) for m in members]
    for metric, fn in (("srank", stable_rank), ("effective_rank", effective_rank), ("feature_norm", feature_norm)):
        out[plasticity_tag(metric, net)] = jnp.mean(jnp.stack([fn(f).astype(jnp.float32) for f in features]))
    return out


def norm_metrics(params: PyTree, grads: PyTree, net: str) -> Dict[str, jax.Array]:
    """The global L2 norm of a network's parameters and of its loss gradient (optax.global_norm)."""
    return {plasticity_tag("param_norm", net): optax.global_norm(params),
            plasticity_tag("grad_norm", net): optax.global_norm(grads)}


def growing_fraction(new_params: PyTree, old_params: PyTree, masks: PyTree) -> float:
    """The fraction of the unpruned kernel weights (mask 1, or every weight where the mask tree has
    None) whose magnitude grew from `old` to `new`; with Eq. 2's WSR counting those that shrank,
    the two add up to 1 less the unchanged ones. Host float."""
    new_k, old_k = named_kernels(new_params), named_kernels(old_params)
    mask_k = {layer_name(p): m for p, m in jax.tree_util.tree_flatten_with_path(masks, is_leaf=_is_none)[0]}
    grown = kept = 0
    for name in new_k:
        live = np.ones(new_k[name].shape, bool) if mask_k.get(name) is None else np.asarray(mask_k[name]) > 0
        grown += int(np.sum((np.abs(np.asarray(new_k[name])) > np.abs(np.asarray(old_k[name]))) & live))
        kept += int(live.sum())
    return grown / kept if kept else 0.0
