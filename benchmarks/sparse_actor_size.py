"""The sparse actor file's size against the actor's dense arrays, on trained actors.

    python benchmarks/sparse_actor_size.py RUN_DIR [RUN_DIR ...]     # run folders with a checkpoint

For each run, its newest checkpoint's acting weights (the actor as it computes: masked, and rescaled under the
text's reading) are written as sparse_actor.save writes `{exp_name}.sparse.npz` at the end of a run, and the
file's size is printed beside the float32 bytes of the actor's dense arrays and the actor's sparsity. A trained
actor's biases and LayerNorm scales are not the zeros and ones of an untrained one, so this is what a user gets.
"""
import glob
import json
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from plad_utils.checkpoints import read_checkpoint  # noqa: E402
from plad_utils import sparse_actor  # noqa: E402


def measure(run_dir: str) -> dict:
    newest = sorted(glob.glob(os.path.join(run_dir, "checkpoints", "step_*.msgpack")))[-1]
    ckpt = read_checkpoint(newest)
    args = json.loads(ckpt["args"])
    params = ckpt["acting_weights"]["params"]
    dense = sum(np.asarray(leaf).size * 4 for layer in params.values() for leaf in layer.values())
    kernels = [np.asarray(layer["kernel"]) for layer in params.values() if "kernel" in layer]
    sparsity = 1 - sum(int((k != 0).sum()) for k in kernels) / sum(k.size for k in kernels)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "actor.sparse.npz")
        layer_norm = bool(args["dwr"]) and args["dwr_form"] == "layernorm"
        act_dim = np.asarray(params["fc_mean"]["kernel"]).shape[1]
        sparse_actor.save(path, params, args["activation"], layer_norm, args["dwr_eps"], np.ones(act_dim), np.zeros(act_dim))
        size = os.path.getsize(path)
    return {"run": os.path.basename(run_dir.rstrip("/")), "step": int(ckpt["step"]), "sparsity": sparsity,
            "dense_bytes": dense, "sparse_file_bytes": size, "ratio": dense / size}


if __name__ == "__main__":
    if len(sys.argv) < 2:
        raise SystemExit("usage: python benchmarks/sparse_actor_size.py RUN_DIR [RUN_DIR ...]")
    for run in sys.argv[1:]:
        m = measure(run)
        print(f"{m['run']}: step {m['step']}, actor sparsity {m['sparsity']:.3f}: dense arrays {m['dense_bytes']:,} B, "
              f".sparse.npz {m['sparse_file_bytes']:,} B, {m['ratio']:.1f}x smaller")
