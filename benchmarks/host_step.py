"""Where a SAC training step's time goes besides the update: the host work of each step (the
jitted act call and its copy to the host, the env step, the buffer's write and minibatch gather),
timed alone and in the training loop's order.

Alone: each piece called back to back (`--calls` times), so it runs warm. In the loop's order
(sample + update every step, then adding the act call, the env step with its buffer write, or
both, which is the loop of plad_sac_jax.py without its logging): what each piece costs once the
update runs between its calls. Last, the alternative tried: the next step's action computed inside
the jitted update (one dispatch less per step; the loop would take its action from the update).
Per method (dense and PlaD at 0.9 as in benchmarks/sac_sps.py), median [range] of interleaved rounds:

    taskset -c 1 python benchmarks/host_step.py [--env-id Hopper-v4] [--methods dense plad] [--rounds 3]
"""

import dataclasses
import os
import statistics
import sys
import time

import jax
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import sac_sps  # noqa: E402
from sac_sps import sac  # noqa: E402
from plad_utils.machine import cpu_model  # noqa: E402


@dataclasses.dataclass
class Bench:
    env_id: str = "Hopper-v4"
    """MuJoCo env of the timed steps"""
    methods: tuple[str, ...] = ("dense", "plad")
    """methods to time (see benchmarks/sac_sps.py --methods)"""
    rounds: int = 3
    """interleaved rounds (each times every piece of every method once)"""
    calls: int = 150
    """calls (or loop steps) per piece, method and round"""


class Step:
    """One method's agent, a filled buffer and a live env: the pieces of a training step."""

    def __init__(self, method: str, env_id: str):
        args, self.agent, self.state, self.masks, self.rb = sac_sps.pruned_agent_and_buffer(
            sac_sps.method_args(method, env_id, total=10_000, learning_starts=1000))
        self.batch_size, self.key = args.batch_size, jax.random.PRNGKey(0)
        self.env = sac.make_env(env_id, 0)
        self.obs, _ = self.env.reset(seed=0)
        self.acting = self.agent.used_weights_of(self.state, self.masks)[0]
        self.action = self.policy_action = self.env.action_space.sample()
        self.i = 0

        def update_and_act(state, masks, batch, obs, key, i):  # the alternative: act inside the update
            state, acting, info = sac.update(self.agent, state, masks, batch)
            return state, acting, info, sac.act(self.agent, acting, obs, key, i)
        self.update_and_act = jax.jit(update_and_act)
        self.next_action = None
        for _ in range(3):  # compile
            self.act(), self.env_step(), self.update(), self.update_fused()
        jax.block_until_ready(self.acting)

    def act(self):
        self.i += 1
        self.action, self.policy_action = (x[0] for x in jax.device_get(
            self.agent.act(self.acting, self.obs[None], self.key, self.i)))

    def env_step(self):
        next_obs, reward, terminated, truncated, _ = self.env.step(self.action)
        self.rb.add(self.obs, self.action, reward, next_obs, terminated, terminated or truncated, self.policy_action)
        self.obs = self.env.reset()[0] if terminated or truncated else next_obs

    def update(self):
        self.state, self.acting, _ = self.agent.update(self.state, self.masks, self.rb.sample(self.batch_size))

    def update_fused(self):
        self.i += 1
        self.state, self.acting, _, self.next_action = self.update_and_act(
            self.state, self.masks, self.rb.sample(self.batch_size), self.obs[None], self.key, self.i)

    def take_fused_action(self):
        self.action, self.policy_action = (x[0] for x in jax.device_get(self.next_action))

    def timed(self, pieces, calls: int) -> float:
        """Microseconds per call of `pieces` run in turn, `calls` times, the device work included."""
        t0 = time.perf_counter()
        for _ in range(calls):
            for piece in pieces:
                piece()
        jax.block_until_ready((self.acting, self.next_action))
        return (time.perf_counter() - t0) / calls * 1e6


def cases(s: Step) -> dict:
    """name -> the pieces that one timed call runs."""
    gather = lambda: s.rb.sample(s.batch_size)  # noqa: E731
    add = lambda: s.rb.add(s.obs, s.action, 0.0, s.obs, False, False, s.policy_action)  # noqa: E731
    step = lambda: s.env.reset() if any(s.env.step(s.action)[2:4]) else None  # noqa: E731
    blocking_update = lambda: jax.block_until_ready(s.update() or s.acting)  # noqa: E731
    return {"alone: act (dispatch + copy)": [s.act], "alone: env step": [step], "alone: buffer add": [add],
            "alone: buffer sample": [gather], "alone: update (blocking)": [blocking_update],
            "loop: sample + update": [s.update], "loop: + act": [s.act, s.update],
            "loop: + env step": [s.env_step, s.update], "loop: + act + env step": [s.act, s.env_step, s.update],
            "loop: act inside the update": [s.take_fused_action, s.env_step, s.update_fused]}


def main(bench: Bench):
    unknown = [m for m in bench.methods if m not in sac_sps.BENCH_METHODS]
    if unknown:
        raise SystemExit(f"error: --methods {' '.join(unknown)}: not one of {', '.join(sac_sps.BENCH_METHODS)}")
    if bench.rounds < 1 or bench.calls < 1:
        raise SystemExit(f"error: --rounds and --calls must be >= 1, got {bench.rounds} and {bench.calls}")
    model = cpu_model()
    print(f"machine: {model}, {os.cpu_count()} cores, cores usable here {sorted(os.sched_getaffinity(0))}; "
          f"{bench.env_id}, {bench.rounds} rounds of {bench.calls} calls", flush=True)
    steps = {m: Step(m, bench.env_id) for m in bench.methods}
    names = list(cases(next(iter(steps.values()))))
    times = {(m, n): [] for m in steps for n in names}
    for r in range(bench.rounds):
        for m, s in steps.items():
            for n, pieces in cases(s).items():
                times[m, n].append(s.timed(pieces, bench.calls))
        print(f"round {r + 1}/{bench.rounds} done", flush=True)
    print(f"\n{'us per call, median [range]':34s}" + "".join(f"{m:>26s}" for m in steps))
    for n in names:
        cells = [f"{statistics.median(t):8.0f} [{min(t):6.0f}-{max(t):6.0f}]" for t in (times[m, n] for m in steps)]
        print(f"{n:34s}" + "".join(f"{c:>26s}" for c in cells))


if __name__ == "__main__":
    main(tyro.cli(Bench))
