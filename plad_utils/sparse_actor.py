"""The pruned SAC actor as a small file, and a numpy-only policy that runs it.

`plad_sac_jax.py --save-model` writes `runs/{run_name}/{exp_name}.sparse.npz` beside the
`.cleanrl_model`: each actor kernel as a bitmask of its nonzero entries (np.packbits) and the
nonzero values in row-major order, the biases, the LayerNorm parameters of the reference reading,
the action scale and bias, and the activation. The weights are those the actor computes with:
Eq. 3's masks applied and, under the text's reading, Eq. 4's standardization folded in (a fixed
kernel's standardization is a fixed kernel). The reference reading's LayerNorm normalizes each
input's pre-activation, so it stays an operation (its scale and bias are stored).

Bitmask + values rather than CSR: a bitmask costs 1 bit per entry, CSR's column indices 16 bits
per nonzero (int16), so the bitmask is smaller at every density above 1/16 (`benchmarks/sparse_actor.py`
measures both). In memory the loader turns each kernel into CSR over its output units, which is
what a batch-1 sparse product wants.

    from plad_utils.sparse_actor import SparseActor
    policy = SparseActor.load("runs/X/plad_sac_jax.sparse.npz")
    action = policy.act(obs)                 # (obs_dim,) or (batch, obs_dim) -> the deterministic action

Needs numpy only.
"""

import json
import zipfile
from typing import Dict

import numpy as np

FORMAT = 1
LAYERS = ("fc1", "fc2", "fc_mean", "fc_logstd")
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # (as plad_sac_jax.Actor)
ACTIVATIONS = {"relu": lambda x: np.maximum(x, 0.0),
               "leaky_relu": lambda x: np.where(x >= 0, x, 0.01 * x),
               "sigmoid": lambda x: 1.0 / (1.0 + np.exp(-x))}


def save(path: str, params: Dict[str, dict], activation: str, layer_norm: bool, ln_eps: float,
         action_scale: np.ndarray, action_bias: np.ndarray):
    """Write an actor's flax params ({"fc1": {"kernel", "bias"}, "ln1": {"scale", "bias"}, ...}, the weights as
    the network computes with them) to `path` (atomically)."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; allowed: {', '.join(ACTIVATIONS)}")
    arrays = {"meta": np.array(json.dumps({"format": FORMAT, "activation": activation, "layer_norm": bool(layer_norm),
                                           "ln_eps": float(ln_eps)})),
              "action_scale": np.asarray(action_scale, np.float32), "action_bias": np.asarray(action_bias, np.float32)}
    for name in LAYERS:
        kernel = np.asarray(params[name]["kernel"], np.float32)
        arrays[f"{name}.shape"] = np.array(kernel.shape, np.int64)
        arrays[f"{name}.bitmask"] = np.packbits(kernel != 0)
        arrays[f"{name}.values"] = kernel[kernel != 0]
        arrays[f"{name}.bias"] = np.asarray(params[name]["bias"], np.float32)
    if layer_norm:
        for name in ("ln1", "ln2"):
            arrays[f"{name}.scale"] = np.asarray(params[name]["scale"], np.float32)
            arrays[f"{name}.bias"] = np.asarray(params[name]["bias"], np.float32)
    from plad_utils.safe_files import save_atomic  # (the loader below needs numpy alone; saving is the plumbing's)

    save_atomic(path, lambda f: np.savez_compressed(f, **arrays))


def dense_kernel(saved, name: str) -> np.ndarray:
    """A stored kernel as a dense (in, out) array."""
    shape = tuple(int(d) for d in saved[f"{name}.shape"])
    kernel = np.zeros(int(np.prod(shape)), np.float32)
    kernel[np.unpackbits(saved[f"{name}.bitmask"], count=kernel.size).astype(bool)] = saved[f"{name}.values"]
    return kernel.reshape(shape)


MAX_ENTRIES = 1 << 28  # a declared kernel shape beyond this (1 GB of float32) is refused, not allocated
MAX_META_BYTES = 1 << 16  # the meta string and a layer's shape: a few dozen bytes each
NPY_HEADER = 1 << 12  # the .npy header of one member (numpy writes 128 bytes; some slack)
LN_EPS_RANGE = (1e-12, 1.0)  # a LayerNorm epsilon outside it is no epsilon (1e-9 gave NaN, -1e9 a wrong action)


def members(meta: dict) -> set:
    """The array names a file of this format holds (every other member is refused)."""
    names = {"meta", "action_scale", "action_bias"}
    names |= {f"{n}.{part}" for n in LAYERS for part in ("shape", "bitmask", "values", "bias")}
    if meta.get("layer_norm"):
        names |= {f"{n}.{part}" for n in ("ln1", "ln2") for part in ("scale", "bias")}
    return names


def read_meta(saved) -> dict:
    """The file's meta record, checked: a JSON object of the format's keys with values of their types."""
    meta = json.loads(str(saved["meta"]))
    if not isinstance(meta, dict):
        raise ValueError(f"its meta is a JSON {type(meta).__name__}, not an object")
    if meta.get("format") != FORMAT:
        raise ValueError(f"sparse actor file format {meta.get('format')!r}; this loader reads format {FORMAT}")
    if meta.get("activation") not in ACTIVATIONS:
        raise ValueError(f"its activation {meta.get('activation')!r} is not one this loader runs "
                         f"({', '.join(ACTIVATIONS)})")
    if not isinstance(meta.get("layer_norm"), bool):
        raise ValueError(f"its layer_norm {meta.get('layer_norm')!r} is not true or false")
    eps = meta.get("ln_eps")
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not LN_EPS_RANGE[0] <= eps <= LN_EPS_RANGE[1]:
        raise ValueError(f"its ln_eps {eps!r} is not in [{LN_EPS_RANGE[0]:g}, {LN_EPS_RANGE[1]:g}]")
    return meta


def declared_shape(saved, name: str) -> tuple:
    """A layer's declared kernel shape (its `{name}.shape` member): two positive integers of at most MAX_ENTRIES
    entries, or ValueError."""
    declared = np.asarray(saved[f"{name}.shape"])
    if declared.dtype.kind not in "iu":
        raise ValueError(f"{name}'s declared shape is of {declared.dtype}, not integers")
    shape = tuple(int(d) for d in declared.ravel())
    if len(shape) != 2 or min(shape) <= 0 or shape[0] * shape[1] > MAX_ENTRIES:
        raise ValueError(f"{name}'s declared shape {shape} is not a kernel's")
    return shape


def check_sizes(npz, meta: dict):
    """Before any member is decompressed: the file holds exactly the format's members, and each one's declared
    (uncompressed) size is at most what its declared shape allows (a 1 MB file holding a compressed 1 GiB member
    peaked at 3.4 GB). `npz`: numpy's NpzFile (its zip's sizes are read from the directory, not decompressed)."""
    sizes = {info.filename[:-len(".npy")]: info.file_size for info in npz.zip.infolist()}
    unknown = sorted(set(sizes) - members(meta))
    if unknown:
        raise ValueError(f"it holds members the format has not: {', '.join(unknown[:5])}")
    for name in ("meta",) + tuple(f"{n}.shape" for n in LAYERS):
        if sizes.get(name, 0) > MAX_META_BYTES:
            raise ValueError(f"its {name} declares {sizes[name]} bytes")
    limits = {}
    for n in LAYERS:
        shape = declared_shape(npz, n)
        limits.update({f"{n}.values": 4 * shape[0] * shape[1], f"{n}.bitmask": -(-shape[0] * shape[1] // 8),
                       f"{n}.bias": 4 * shape[1]})
    hidden, actions = limits["fc1.bias"], limits["fc_mean.bias"]
    limits.update({"action_scale": actions, "action_bias": actions})
    limits.update({f"{n}.{part}": hidden for n in ("ln1", "ln2") for part in ("scale", "bias")})
    for name, limit in limits.items():
        if sizes.get(name, 0) > limit + NPY_HEADER:
            raise ValueError(f"its {name} declares {sizes[name]} bytes, more than its declared shape allows ({limit})")


def check(saved):
    """A file's arrays against each other, before anything is allocated from them: each kernel's declared
    shape against its bitmask, values and bias, the layers' shapes against each other, every array's dtype and
    shape, finite values. ValueError saying what does not fit."""
    meta = read_meta(saved)
    shapes = {}
    for name in LAYERS:
        shape = declared_shape(saved, name)
        bitmask, values = np.asarray(saved[f"{name}.bitmask"]), np.asarray(saved[f"{name}.values"])
        if bitmask.dtype != np.uint8 or bitmask.shape != (-(-shape[0] * shape[1] // 8),):
            raise ValueError(f"{name}'s bitmask does not fit its shape {shape}")
        if values.ndim != 1 or int(np.unpackbits(bitmask, count=shape[0] * shape[1]).sum()) != values.size:
            raise ValueError(f"{name} has {values.size} values for the bitmask's nonzeros")
        if np.asarray(saved[f"{name}.bias"]).shape != (shape[1],):
            raise ValueError(f"{name}'s bias does not fit its shape {shape}")
        shapes[name] = shape
    hidden = shapes["fc1"][1]
    actions = shapes["fc_mean"][1]
    fits = (shapes["fc2"][0] == hidden and shapes["fc_mean"][0] == shapes["fc_logstd"][0] == shapes["fc2"][1]
            and shapes["fc_logstd"][1] == actions and np.asarray(saved["action_scale"]).shape == (actions,)
            == np.asarray(saved["action_bias"]).shape)
    if not fits:  # (an action_scale of shape (3, 1) broadcast act() into a wrong shape)
        raise ValueError(f"the layers' shapes do not chain ({', '.join(f'{n} {s}' for n, s in shapes.items())}, "
                         f"action_scale {np.asarray(saved['action_scale']).shape})")
    if meta["layer_norm"]:
        for name in ("ln1", "ln2"):
            width = shapes["fc1" if name == "ln1" else "fc2"][1]
            for part in ("scale", "bias"):
                if np.asarray(saved[f"{name}.{part}"]).shape != (width,):
                    raise ValueError(f"{name}.{part} is of shape {np.asarray(saved[f'{name}.{part}']).shape}, "
                                     f"not ({width},)")
    arrays = {k: np.asarray(saved[k]) for k in saved if k != "meta" and not k.endswith(".shape") and not k.endswith(".bitmask")}
    for k, a in arrays.items():
        if a.dtype.kind != "f":  # (complex or integer weights: numpy computes with them, into NaN or a wrong dtype)
            raise ValueError(f"{k} is of {a.dtype}, not a float")
    if not all(np.isfinite(a.astype(np.float64)).all() for a in arrays.values()):
        raise ValueError("it holds NaN or infinite weights")


class CSRKernel:
    """x @ W for a sparse (in, out) kernel W, stored as CSR over its output units (the rows of W^T)."""

    def __init__(self, kernel: np.ndarray):
        t = np.ascontiguousarray(kernel.T)
        self.out_dim = t.shape[0]
        rows, self.cols = np.nonzero(t)
        self.values = t[rows, self.cols]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=self.out_dim))])
        # np.add.reduceat sums products[starts[k]:starts[k + 1]]; an output unit without a nonzero has no
        # segment, so it is left out of the starts and stays 0 (the usual case, every unit reached, needs no mask)
        self.nonempty = indptr[:-1] < indptr[1:]
        self.starts = indptr[:-1][self.nonempty]
        self.every_unit_reached = bool(self.nonempty.all())

    def apply(self, x: np.ndarray) -> np.ndarray:
        """x @ W for x of shape (..., in)."""
        products = np.take(x, self.cols, axis=-1) * self.values  # (batch, nnz)
        if self.every_unit_reached:
            return np.add.reduceat(products, self.starts, axis=-1)
        out = np.zeros(x.shape[:-1] + (self.out_dim,), np.float32)
        out[..., self.nonempty] = np.add.reduceat(products, self.starts, axis=-1)
        return out


class SparseActor:
    """The deterministic SAC policy of a `.sparse.npz` file, in numpy: sparse kernels (CSR) by default,
    or the same weights as dense arrays (`sparse=False`, for comparison)."""

    def __init__(self, saved, sparse: bool = True):
        meta = read_meta(saved)
        self.activation = ACTIVATIONS[meta["activation"]]
        self.layer_norm, self.ln_eps = meta["layer_norm"], meta["ln_eps"]
        self.action_scale, self.action_bias = saved["action_scale"], saved["action_bias"]
        self.kernels = {name: (CSRKernel(dense_kernel(saved, name)) if sparse else dense_kernel(saved, name))
                        for name in LAYERS}
        self.sparse = sparse
        self.biases = {name: saved[f"{name}.bias"] for name in LAYERS}
        self.ln = {name: (saved[f"{name}.scale"], saved[f"{name}.bias"]) for name in ("ln1", "ln2")} if self.layer_norm else {}

    @classmethod
    def load(cls, path: str, sparse: bool = True) -> "SparseActor":
        """The actor of a `{exp_name}.sparse.npz`; a file that is not one raises ValueError naming it."""
        try:
            with np.load(path, allow_pickle=False) as saved:
                if not hasattr(saved, "zip"):  # (a bare .npy array, not an archive of them)
                    raise ValueError("a single array, not an archive of them")
                try:
                    check_sizes(saved, read_meta(saved))  # (before any member is decompressed)
                except KeyError as e:  # (another npz)
                    raise LookupError(e) from None
                except ValueError as e:
                    raise RuntimeError(e) from None
                arrays = {name: saved[name] for name in saved.files}
        except FileNotFoundError:
            raise
        except LookupError as e:
            raise ValueError(f"{path!r} is not a sparse actor file (no {e} in it)") from None
        except RuntimeError as e:
            raise ValueError(f"{path!r} is not a usable sparse actor file: {e}") from None
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as e:  # (a damaged or truncated file)
            raise ValueError(f"{path!r} is not a sparse actor file ({type(e).__name__}: {e})") from None
        try:
            check(arrays)
            return cls(arrays, sparse)
        except KeyError as e:  # (another npz)
            raise ValueError(f"{path!r} is not a sparse actor file (no {e} in it)") from None
        except ValueError as e:
            raise ValueError(f"{path!r} is not a usable sparse actor file: {e}") from None

    def dense(self, x: np.ndarray, name: str) -> np.ndarray:
        kernel = self.kernels[name]
        return (kernel.apply(x) if self.sparse else x @ kernel) + self.biases[name]

    def hidden(self, x: np.ndarray, i: int) -> np.ndarray:
        z = self.dense(x, f"fc{i}")
        if self.layer_norm:  # flax's LayerNorm: over the units, biased variance
            scale, bias = self.ln[f"ln{i}"]  # (sums, not np.mean: at batch 1 numpy's mean costs more than the product)
            centred = z - z.sum(-1, keepdims=True) * (1.0 / z.shape[-1])
            var = np.square(centred).sum(-1, keepdims=True) * (1.0 / z.shape[-1])
            z = centred * (scale / np.sqrt(var + self.ln_eps)) + bias
        return self.activation(z)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action tanh(mean) * scale + bias, for one observation or a batch."""
        x = np.asarray(obs, np.float32)
        x = self.hidden(self.hidden(x, 1), 2)
        return np.tanh(self.dense(x, "fc_mean")) * self.action_scale + self.action_bias


def file_sparsity(path: str) -> float:
    """The fraction of zero entries over the file's kernels."""
    with np.load(path) as saved:
        zeros = total = 0
        for name in LAYERS:
            size = int(np.prod(saved[f"{name}.shape"]))
            total += size
            zeros += size - len(saved[f"{name}.values"])
    return zeros / total
