"""Are two runs the same run? Compares every TensorBoard scalar of two run folders, step for step.

    python tools/same_scalars.py RUN_A RUN_B        # exit 0: identical; 1: the differences are printed

A refactor must not change what a run computes: run the same command (same seed) before and after it and
compare the two folders. Wall-clock scalars (charts/SPS) are left out; every other tag must have the same
steps and bit-identical values, and a tag present in only one run is a difference.
"""
import os
import sys

import numpy as np
from tensorboard.backend.event_processing import event_accumulator

WALL_CLOCK = ("charts/SPS",)


def scalars(run_dir: str) -> dict:
    acc = event_accumulator.EventAccumulator(run_dir, size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {t: (np.array([e.step for e in acc.Scalars(t)]), np.array([e.value for e in acc.Scalars(t)], np.float64))
            for t in acc.Tags()["scalars"] if t not in WALL_CLOCK}


def differences(a: dict, b: dict) -> list:
    out = [f"{t}: only in the {'first' if t in a else 'second'} run" for t in sorted(set(a) ^ set(b))]
    for t in sorted(set(a) & set(b)):
        (sa, va), (sb, vb) = a[t], b[t]
        if not np.array_equal(sa, sb):
            out.append(f"{t}: steps differ ({len(sa)} vs {len(sb)} values)")
        elif not np.array_equal(va, vb, equal_nan=True):
            i = int(np.flatnonzero(~((va == vb) | (np.isnan(va) & np.isnan(vb))))[0])
            out.append(f"{t}: first difference at step {sa[i]}: {va[i]!r} vs {vb[i]!r}")
    return out


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit("usage: python tools/same_scalars.py RUN_A RUN_B")
    for run in sys.argv[1:]:
        if not os.path.isdir(run):
            raise SystemExit(f"error: {run} is not a folder")
    a, b = scalars(sys.argv[1]), scalars(sys.argv[2])
    if not a:
        raise SystemExit(f"error: {sys.argv[1]} has no scalars")
    diff = differences(a, b)
    print("\n".join(diff) if diff else f"same: {len(a)} tags, {sum(len(s) for s, _ in a.values())} values")
    sys.exit(1 if diff else 0)
