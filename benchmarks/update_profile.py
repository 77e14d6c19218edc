"""Where the time of one SAC update goes, kernel by kernel (jax.profiler), dense SAC against PlaD.

Each method's jitted update (built as benchmarks/sac_sps.py builds it: sparse ones pruned to 0.9
first, batches from a filled buffer) runs --iters times under jax.profiler.trace; the XLA CPU
client's kernel events are summed by kernel, per update. Printed per method: the wall time of an
update (timed without the profiler, which slows the run), the time inside kernels, the time by
kind of kernel (matmuls, reductions, elementwise fusions, copies), and the
slowest kernels. Methods are measured in turn, --rounds times (this machine's speed drifts);
figures are medians over rounds.

    python benchmarks/update_profile.py [--methods dense plad dense-layernorm] [--rounds 3] [--iters 200]
"""

import collections
import dataclasses
import glob
import os
import re
import statistics
import sys
import tempfile
import time

import jax
import tyro
from jax.profiler import ProfileData

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sac_sps  # noqa: E402  (benchmarks/ is on sys.path when this file runs)
from plad_utils.machine import cpu_model  # noqa: E402


@dataclasses.dataclass
class Profile:
    env_id: str = "Hopper-v4"
    """MuJoCo env whose observation and action sizes the networks take"""
    methods: tuple[str, ...] = ("dense", "plad", "dense-layernorm")
    """methods to profile (as benchmarks/sac_sps.py names them)"""
    rounds: int = 3
    """rounds (each profiles every method once, in turn)"""
    iters: int = 200
    """updates per method and round under the profiler"""
    top: int = 12
    """slowest kernels listed per method"""


def kernel_kind(name: str, hlo: str) -> str:
    """By what the kernel computes (its fused computation's HLO): a matmul (a dot, fused or not), a
    reduction (sums over a batch or a layer: the LayerNorm's statistics, losses, their gradients'
    sums), an elementwise fusion, or a copy."""
    if name.startswith("dot") or " dot(" in hlo:
        return "matmul"
    if " reduce(" in hlo or name.startswith("reduce"):
        return "reduction"
    return "copy" if name.startswith("copy") else "elementwise"


def computations(text: str) -> dict:
    """The HLO text of each fused computation, by the name of the instruction that calls it."""
    bodies = dict(re.findall(r"\n(%?[\w.\-]+) [^\n]*\{\n(.*?)\n\}", text, re.S))
    calls = {}
    for inst, callee in re.findall(r"%?([\w.\-]+) = [^\n]*calls=%?([\w.\-]+)", text):
        calls[inst] = bodies.get(callee, bodies.get("%" + callee, ""))
    return calls


def build(method: str, env_id: str):
    """(update function with its arguments bound, its compiled HLO text) for one method."""
    args, agent, state, masks, rb = sac_sps.pruned_agent_and_buffer(sac_sps.method_args(method, env_id, 6000, 1000))
    carry = [state]

    def run(iters: int):
        state = carry[0]
        for _ in range(iters):
            state, acting, _ = agent.update(state, masks, rb.sample(args.batch_size, args.nstep))
        jax.block_until_ready(acting)
        carry[0] = state

    run(20)  # compile and warm up
    text = agent.update.lower(state, masks, rb.sample(args.batch_size, args.nstep)).compile().as_text()
    return run, text


def profile_once(run, iters: int) -> tuple:
    """(wall seconds per update without the profiler, {kernel name: seconds per update under it}),
    each over `iters` updates."""
    t0 = time.perf_counter()
    run(iters)
    wall = (time.perf_counter() - t0) / iters
    out = tempfile.mkdtemp()
    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0  # (tracing every Python call would dominate the update's time)
    with jax.profiler.trace(out, profiler_options=options):
        run(iters)
    data = ProfileData.from_file(glob.glob(os.path.join(out, "**", "*.xplane.pb"), recursive=True)[0])
    kernels = collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            if "XLA" not in line.name:  # the CPU client's threads run the kernels
                continue
            for e in line.events:
                if not e.name.startswith(("end: ", "Thunk", "Threadpool")):
                    kernels[e.name] += e.duration_ns * 1e-9 / iters
    return wall, kernels


def main(p: Profile):
    print(f"machine: {cpu_model()}; jax {jax.__version__}; {p.env_id}; {p.iters} updates x {p.rounds} rounds per method")
    built = {m: build(m, p.env_id) for m in p.methods}
    walls, kernels = collections.defaultdict(list), collections.defaultdict(list)
    for _ in range(p.rounds):
        for m in p.methods:
            wall, k = profile_once(built[m][0], p.iters)
            walls[m].append(wall)
            kernels[m].append(k)
    base = None
    for m in p.methods:
        names = set().union(*kernels[m])
        per = {n: statistics.median(k.get(n, 0.0) for k in kernels[m]) for n in names}
        hlo = computations(built[m][1])
        kinds = collections.Counter()
        for n, t in per.items():
            kinds[kernel_kind(n, hlo.get(n, ""))] += t
        wall, inside = statistics.median(walls[m]), sum(per.values())
        base = base or wall
        print(f"\n{m}: {wall * 1e3:.2f} ms per update without the profiler ({base / wall:.1%} of {p.methods[0]}'s "
              f"rate; range {min(walls[m]) * 1e3:.2f}-{max(walls[m]) * 1e3:.2f} ms); {len(names)} kernels, "
              f"{inside * 1e3:.2f} ms inside them under the profiler")
        for kind, t in kinds.most_common():
            print(f"  {kind:17s} {t * 1e3:6.2f} ms  {t / inside:6.1%}")
        print("  slowest kernels:")
        for n, t in sorted(per.items(), key=lambda x: -x[1])[:p.top]:
            print(f"    {n:40s} {t * 1e6:7.1f} us  {kernel_kind(n, hlo.get(n, ''))}")


if __name__ == "__main__":
    main(tyro.cli(Profile))
