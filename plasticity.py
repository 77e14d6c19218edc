"""The plasticity metrics, the one definition the training scripts log and `wsr_probe.py` reads.

Section 4's own (host floats, measured every k steps): `weight_shrinkage_ratio` (Eq. 2), `layer_wsr`,
`model_wsr`, `shrinking_set`, `overlap_coefficient`, `growing_fraction`; and the field's, on a batch each
--log-freq steps (jittable): dormant units (`dormant_ratio`), `stable_rank`, `effective_rank`,
`feature_norm`, the parameter and gradient norms (`activation_metrics`, `norm_metrics`), logged as
plasticity/{metric}_{net}[/{layer}] (`plasticity_tag`); and App. B.2's `policy_distance` of the buffer's oldest
data from the current policy. Definitions and sources:
docs/implementation-notes.md, "Plasticity metrics".
"""

from typing import Any, Dict, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from common_prune import is_none, layer_name, named_kernels

PyTree = Any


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
    mask_k = {layer_name(p): m for p, m in jax.tree_util.tree_flatten_with_path(masks, is_leaf=is_none)[0]}
    grown = kept = 0
    for name in new_k:
        live = np.ones(new_k[name].shape, bool) if mask_k.get(name) is None else np.asarray(mask_k[name]) > 0
        grown += int(np.sum((np.abs(np.asarray(new_k[name])) > np.abs(np.asarray(old_k[name]))) & live))
        kept += int(live.sum())
    return grown / kept if kept else 0.0


# --- The policy's distance from its buffer (App. B.2) -------------------------------------------
POLICY_DISTANCE_K = 256  # App. B.2: K = the batch size


def policy_distance(policy_actions: np.ndarray, buffer_actions: np.ndarray) -> float:
    """App. B.2: D(B, phi) = 1/K sum over OldK(B) of ||pi(s_i; phi) - a_i||_2, with pi the
    deterministic (mean) action of the current policy at the K oldest transitions' states."""
    return float(np.mean(np.linalg.norm(policy_actions - buffer_actions, axis=-1)))
