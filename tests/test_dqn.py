"""plad_dqn_jax.py: the frame-deduplicated replay memory against the stacks the env produced,
bad input, and a short end-to-end run that trains, prunes and logs the plasticity metrics."""

import dataclasses
import glob
import os

import numpy as np
import pytest
from flax import serialization
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import plad_dqn_jax as dqn
from plad_utils.checkpoints import read_checkpoint


def collect(env, rb, steps, seed=0):
    """Random play; returns {slot: (obs, next_obs)} as the env produced them."""
    rng = np.random.default_rng(seed)
    produced = {}
    obs, _ = env.reset(seed=seed)
    rb.start_episode(obs)
    for _ in range(steps):
        action = int(rng.integers(env.action_space.n))
        next_obs, reward, terminated, truncated, _ = env.step(action)
        produced[rb.next_slot] = (np.array(obs), np.array(next_obs))
        rb.add(action, reward, next_obs, terminated)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
            rb.start_episode(obs)
    return produced


def test_frame_memory_rebuilds_the_env_stacks_across_episodes_and_wraparound():
    env = dqn.make_env("BreakoutNoFrameskip-v4", seed=0)
    rb = dqn.FrameReplayMemory(120, seed=0)
    produced = collect(env, rb, 400)  # several lives (episodes) and three times around the ring
    assert rb.next_slot > 3 * rb.capacity and rb.oldest == rb.next_slot - rb.capacity
    live = np.arange(rb.oldest, rb.next_slot)
    slots = live[rb.valid(live)]
    assert len(slots) > 90
    starts = {int(rb.episode_start[s % rb.capacity]) for s in slots}
    assert len(starts) > 1  # stacks of more than one episode are checked
    obs, next_obs = rb._stacks(slots)
    for i, s in enumerate(slots):
        np.testing.assert_array_equal(obs[i], produced[s][0])
        np.testing.assert_array_equal(next_obs[i], produced[s][1])
    # an overwritten frame makes its transitions unsampleable; reset slots hold no transition
    assert not rb.valid(np.array([rb.oldest - 1])).any()
    batch = rb.sample(64)
    assert batch.obs.shape == (64, 4, 84, 84) and batch.obs.dtype == np.uint8


def test_memory_reset_leaves_nothing_to_sample_from_before():
    """Bug caught: a stack whose older frames were written before a memory reset (the episode
    runs across it) is sampled, or a transition from before the reset is. Every frame here holds
    its own slot number, so each sampled frame says where it came from."""
    rb = dqn.FrameReplayMemory(500, frame_shape=(2, 2), seed=0)
    frame = lambda slot: np.full((1, 2, 2), slot, np.uint8)  # noqa: E731
    rb.start_episode(frame(0))  # slot 0; one episode for the whole test
    for slot in range(1, 51):
        rb.add(0, float(slot), frame(slot), False)
    rb.clear()  # reset at slot 51, mid-episode
    for slot in range(51, 81):
        rb.add(0, float(slot), frame(slot), False)
    batch = rb.sample(512)
    slots = batch.rewards.astype(np.int64)  # the reward of the transition in slot s is s
    assert set(slots.tolist()) == set(range(55, 81))  # 51-54 need frames from before the reset
    expected_obs = slots[:, None] + np.arange(-4, 0)  # frames of slots s-4 .. s-1, all after the reset
    np.testing.assert_array_equal(batch.obs[:, :, 0, 0], expected_obs)
    np.testing.assert_array_equal(batch.next_obs[:, :, 0, 0], expected_obs + 1)
    assert batch.obs.min() >= 51


def test_replay_memory_takes_at_most_8kb_per_transition():
    rb = dqn.FrameReplayMemory(10_000)
    assert rb.nbytes / rb.capacity <= 8 * 1024


@pytest.mark.parametrize("overrides, flag", [
    (dict(env_id="Hopper-v4"), "--env-id"),
    (dict(env_id="ALE/Breakout-v5"), "--env-id"),
    (dict(target_sparsity=1.5, prune_method="plad"), "--target-sparsity"),
    (dict(prune_method="dense", target_sparsity=0.5), "--prune-method dense"),
    (dict(prune_method="plad", target_sparsity=0.0), "--target-sparsity 0"),  # a dense run under a sparse name
    (dict(prune_method="dense", prune_start=100), "--prune-start set the pruning schedule"),  # was taken, did nothing
    (dict(memory_reset=True, memory_reset_interval=100, collection_after_reset=100), "--memory-reset-interval"),
    (dict(prune_method="dense", collection_after_reset=100), "--collection-after-reset sets PlaD's memory reset"),
    (dict(prune_method="plad", dwr=False, dwr_gain="none"), "--dwr-gain sets PlaD's DWR"),  # was taken, did nothing
    (dict(eval_episodes=3), "--eval-episodes sets the games of --eval-model"),  # likewise
    (dict(eval_epsilon=0.0), "--eval-epsilon sets the games of --eval-model"),
    (dict(exploration_steps=1000, exploration_fraction=0.5), "--exploration-steps and --exploration-fraction both set"),
    (dict(buffer_size=2000, learning_starts=4000), "--learning-starts"),
    (dict(learning_rate=float("nan")), "--learning-rate"),
    (dict(learning_rate=-1e-4), "--learning-rate"),
    (dict(runs_dir="/proc/nope"), "--runs-dir"),
    (dict(seed=-1), "--seed must be in [0, 2147483647], got -1"),  # was numpy's traceback at the start of training
])
def test_bad_input_is_one_clear_line_and_writes_nothing(tmp_path, overrides, flag):
    with pytest.raises(SystemExit) as exc:
        dqn.main(dataclasses.replace(dqn.Args(), **{"runs_dir": str(tmp_path / "runs"), **overrides}))
    assert str(exc.value).startswith("error: ") and flag in str(exc.value)
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_end_to_end_trains_prunes_and_logs_plasticity(tmp_path):
    args = dataclasses.replace(
        dqn.Args(), total_timesteps=700, learning_starts=200, buffer_size=1000, batch_size=8, train_frequency=4,
        target_network_frequency=100, prune_method="magnitude", prune_start=200, prune_end=500, prune_freq=100,
        memory_reset=True, memory_reset_interval=350, collection_after_reset=50,
        track_wsr_freq=175, probe_batch_size=16, log_freq=100, progress_freq=700, checkpoint_freq=175,
        save_model=True, runs_dir=str(tmp_path))
    run_dir = dqn.main(args)
    ea = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    for tag in ("losses/td_loss", "losses/q_values", "charts/epsilon", "charts/SPS", "plasticity/wsr",
                "plasticity/wsr_mean", "plasticity/grad_shrinkage", "plasticity/overlap", "plasticity/wsr/conv1/kernel",
                "plasticity/dormant_tau0.025_q_network/conv1", "plasticity/srank_q_network",
                "plasticity/grad_norm_q_network", "plasticity/grown_q_network"):
        assert tag in tags, tag
    assert ea.Scalars("sparsity/q_network")[-1].value == pytest.approx(0.9, abs=0.002)
    with open(os.path.join(run_dir, "plad_dqn_jax.cleanrl_model"), "rb") as f:
        model = serialization.msgpack_restore(f.read())
    kernels = [v["kernel"] for v in model["params"].values()]
    zeros = sum(int(np.sum(k == 0)) for k in kernels)
    assert zeros / sum(k.size for k in kernels) == pytest.approx(0.9, abs=0.002)
    ckpts = sorted(glob.glob(os.path.join(run_dir, "checkpoints", "*.msgpack")))
    assert [os.path.basename(c) for c in ckpts] == [f"step_{s:08d}.msgpack" for s in (175, 350, 525, 700)]
    ckpt = read_checkpoint(ckpts[-1])
    assert ckpt["algorithm"] == "dqn" and ckpt["probe_gradients"] is not None
    # the online WSR at 700 (k = 175) against Eq. 2 computed here from the two checkpoints' weights
    old = read_checkpoint(ckpts[-2])
    kernels = lambda c: [v["kernel"] for v in c["state"]["q_params"]["params"].values()]  # noqa: E731
    per_layer = [np.mean(np.abs(new) < np.abs(prev)) for new, prev in zip(kernels(ckpt), kernels(old))]
    # every k steps after the first (the reference), the memory reset's step at 350 included: it was skipped,
    # because the memory could not give a probe batch, which only the first measurement draws
    assert [e.step for e in ea.Scalars("plasticity/wsr_mean")] == [350, 525, 700]
    assert ea.Scalars("plasticity/wsr_mean")[-1].value == pytest.approx(np.mean(per_layer), abs=1e-6)
    assert ea.Scalars("plasticity/wsr")[-1].value == pytest.approx(np.sum(per_layer), abs=1e-5)
    # Training FLOPs from 600 to 700, after the last mask update (at 500): 25 updates (every 4th step) of
    # 8 inputs x 4 forward passes, each conv weight kept used once per output position of the Nature CNN
    # on 84x84 frames (20x20, 9x9, 7x7), each dense weight once
    flops = {e.step: e.value for e in ea.Scalars("charts/train_flops")}
    kept = {name: int(np.sum(m["kernel"])) for name, m in ckpt["masks"]["q_network"]["params"].items()}
    forward = 2 * (400 * kept["conv1"] + 81 * kept["conv2"] + 49 * kept["conv3"] + kept["fc1"] + kept["q_head"])
    assert flops[700] - flops[600] == pytest.approx(25 * 8 * 4 * forward, rel=1e-6)


def test_dqn_speed_benchmark_runs_what_it_says():
    """benchmarks/dqn_sps.py builds its runs' command lines by hand. A flag the script renamed would show only
    as a failed benchmark; a memory reset (updates paused) or pruning inside the measured phase would inflate or
    deflate PlaD's SPS. Each command must parse, and PlaD's must be at 0.9 and without a reset in the run."""
    import importlib.util
    from plad_utils import cli_help
    spec = importlib.util.spec_from_file_location("dqn_sps", os.path.join(os.path.dirname(dqn.__file__), "benchmarks", "dqn_sps.py"))
    bench_module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_module)
    bench = bench_module.Bench()
    total = bench.learning_starts + 1000 + bench.learning_steps  # the long run
    for method in ("dense", "plad"):
        _, argv = bench_module.command(method, bench, total, "unused-runs-dir")
        assert argv[0].endswith("plad_dqn_jax.py")
        args = dqn.resolve_args(cli_help.cli(dqn.Args, args=argv[1:]))
        assert (args.total_timesteps, args.learning_starts, args.buffer_size) == (total, bench.learning_starts, bench.buffer_size)
        assert args.prune_method == method
        if method == "plad":
            assert args.target_sparsity == 0.9 and args.dwr
            assert args.prune_end <= args.learning_starts  # at 0.9 before the first timed update
            assert args.memory_reset_interval > total  # no reset inside the run
