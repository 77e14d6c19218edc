# PlaD: Plasticity-Driven Sparsity Training (SAC on MuJoCo), one file, CleanRL style.
"""SAC with Plasticity-Driven Sparsity Training (PlaD) and the paper's sparse baselines.

PlaD (Sections 5-6 of the paper) = iterative magnitude pruning from a dense network to the
target sparsity (ERK layer distribution, polynomial schedule) + periodic memory reset (empty
the replay buffer, collect fresh transitions before updating again) + dynamic weight rescaling
(DWR). `--plad-reading` picks the paper's text (Eq. 4 DWR, a reset every 20k steps, Table 7) or
its public reference code (LayerNorm DWR, a reset every 20% of the run; the default, see the
README). `--prune-method` and the toggles give the baselines and the ablations of Table 1.

    python plad_sac_jax.py --env-id Ant-v4 --target-sparsity 0.9
"""

import json
import os
import random
import time
import dataclasses
import functools
import glob
import signal
import sys
from dataclasses import asdict, dataclass
from typing import Literal, NamedTuple, Optional

import flax.linen as nn
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro
from flax import serialization
from tensorboard.compat.proto import event_pb2, summary_pb2
from tensorboard.plugins.text import metadata as text_metadata
from tensorboard.summary.writer.event_file_writer import EventFileWriter
from tensorboard.util import tensor_util

import common_prune as cp

CHECKPOINT_FORMAT = 2  # 2: replay buffer, env states and loop state, for an exact resume


PruneMethod = Literal[  # the choices of --prune-method (and of the SPS benchmark's --methods)
    "dense", "plad", "magnitude", "random", "static", "set", "rigl", "rlx2"]
DENSE_TO_SPARSE = ("plad", "magnitude", "random")  # start dense, prune on the polynomial schedule
SPARSE_TO_SPARSE = ("static", "set", "rigl", "rlx2")  # sparse at the target from the first step
DYNAMIC_TOPOLOGY = ("set", "rigl", "rlx2")  # drop-and-grow topology updates
PladReading = Literal["text", "reference"]  # the choices of --plad-reading
DEFAULT_PLAD_READING: PladReading = "reference"  # decided by measurement: README, Implementation notes


def plad_reading_defaults(reading: PladReading, total_timesteps: int) -> dict:
    """The values a reading of PlaD gives the flags of its components left unset (None).
    text: Section 5 and Table 7 as printed: DWR is Eq. 4's weight standardization; the buffer is
    emptied every 20k env steps, then 5k transitions are collected as part of the run's steps with
    gradient steps paused; pruning from 20% to 80% of the run, a mask update every 1000 env steps.
    reference: the public reference code (louieworth/jaxrl, branch sparse): DWR is a LayerNorm on
    each hidden pre-activation; reset every 20% of the run (its 200k of 1M) and 10k transitions
    collected outside the step counter; pruning on the optimizer-step clock from 1% to 100% of the
    run, every 1% (its 10k to 1M, every 10k). At 1M steps these are the reference code's values."""
    t = total_timesteps
    if reading == "text":
        return dict(dwr_form="weights", memory_reset_interval=20_000, collection_after_reset=5000,
                    collection_counts_steps=True, schedule_clock="env",
                    prune_start=int(0.2 * t), prune_end=int(0.8 * t), prune_freq=1000)
    return dict(dwr_form="layernorm", memory_reset_interval=max(1, t // 5), collection_after_reset=10_000,
                collection_counts_steps=False, schedule_clock="grad",
                prune_start=t // 100, prune_end=t, prune_freq=max(1, t // 100))


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run name)"""
    seed: int = 1
    """seed of the experiment (env, networks, buffer sampling, random masks)"""
    env_id: str = "Hopper-v4"
    """the gymnasium MuJoCo environment id (HalfCheetah-v4, Hopper-v4, Walker2d-v4, Ant-v4, ...)"""
    total_timesteps: int = 1_000_000
    """total environment steps"""

    # SAC (Table 7 of the paper)
    buffer_size: int = 1_000_000
    """replay buffer capacity (transitions)"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """Polyak coefficient of the target critics, updated every gradient step"""
    batch_size: int = 256
    """minibatch size of each gradient step"""
    learning_starts: int = 10_000
    """environment steps of uniform random actions before the first gradient step (10000: jaxrl's, the SAC that
    App. B.1 names; CleanRL and SB3 use 5000)"""
    policy_lr: float = 3e-4
    """Adam learning rate of the actor"""
    q_lr: float = 3e-4
    """Adam learning rate of the critics (and of the entropy temperature)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of actor and critics"""
    activation: Literal["relu", "leaky_relu", "sigmoid"] = "relu"
    """hidden activation of actor and critics (App. A's activation ablation)"""
    alpha: float = 0.2
    """entropy temperature when --no-autotune (with --autotune it starts at 1.0)"""
    autotune: bool = True
    """tune the entropy temperature automatically towards --target-entropy-scale * -dim(A), starting from 1.0"""
    target_entropy_scale: float = 0.5
    """the autotuned temperature's target entropy is -scale * dim(A): 0.5 as in jaxrl (the SAC that App. B.1 names),
    1.0 as in CleanRL and SB3"""

    # Pruning
    prune_method: PruneMethod = "plad"
    """dense: no pruning; plad: magnitude pruning + memory reset + DWR; magnitude / random: iterative pruning alone;
    static / set / rigl: sparse from the start (random ERK mask), fixed / SET / RigL topology;
    rlx2: RigL from a magnitude ERK mask + delayed n-step TD target + dynamic buffer"""
    target_sparsity: Optional[float] = None
    """final fraction of kernel weights pruned, the same for actor and critics; None = 0.9 (0 for dense)"""
    sparsity_distribution: Literal["erk", "uniform"] = "erk"
    """how the target sparsity is spread over the layers of each network"""
    plad_reading: Optional[PladReading] = None
    """which reading of PlaD fills the flags left unset whose help says "the reading's": text (Section 5 and Table 7
    as printed) or reference (the public reference code, its intervals as fractions of the run); None = reference
    for plad, text for the other methods (README: PlaD as the paper's text reads, and as its reference code runs it)"""
    prune_start: Optional[int] = None
    """step at which pruning starts; None = the reading's (text: 20% of --total-timesteps, reference: 1%)"""
    prune_end: Optional[int] = None
    """step at which the target sparsity is reached; None = the reading's (text: 80% of --total-timesteps,
    reference: 100%)"""
    prune_freq: Optional[int] = None
    """steps between mask updates of the polynomial schedule; None = the reading's (text: 1000, reference: 1% of
    --total-timesteps)"""
    schedule_clock: Optional[Literal["env", "grad"]] = None
    """what --prune-start, --prune-end and --prune-freq count (plad, magnitude, random): env steps, or gradient
    steps (Jaxpruner's optimizer-update count, as the reference code runs it); None = the reading's (text: env,
    reference: grad)"""
    mask_update_freq: Optional[int] = None
    """set / rigl / rlx2: env steps between topology updates (drop and grow); None = 1000 (rlx2: 10000)"""
    drop_fraction: float = 0.5
    """set / rigl / rlx2: initial fraction of each layer's active weights dropped and regrown, cosine-decayed to 0"""
    mask_update_end: Optional[int] = None
    """set / rigl / rlx2: env step where the drop fraction reaches 0; None = 80% of --total-timesteps
    (rlx2: --total-timesteps minus --learning-starts)"""

    # RLx2 (Tan et al. 2023): RigL topology + delayed multi-step TD target + dynamic buffer
    nstep: Optional[int] = None
    """rlx2: steps of the multi-step TD target; None = 3"""
    nstep_delay: Optional[int] = None
    """rlx2: gradient steps with 1-step targets before the n-step target is used; None = 300000"""
    dynamic_buffer: tyro.conf.DisallowNone[Optional[bool]] = None
    """rlx2: drop the buffer's oldest data while it is far from the current policy; unset = on for rlx2"""
    buffer_min_size: int = 200_000
    """rlx2: the dynamic buffer never drops data below this many transitions"""
    buffer_threshold: float = 0.2
    """rlx2: the policy distance of the oldest data above which the dynamic buffer drops data"""
    buffer_adjust_interval: int = 10_000
    """rlx2: env steps between checks of the dynamic buffer"""
    buffer_drop_fraction: float = 0.1
    """rlx2: fraction of the buffer's oldest data dropped at a check that exceeds the threshold"""

    # PlaD's two components (defaults: on for plad, off for every other method)
    memory_reset: tyro.conf.DisallowNone[Optional[bool]] = None
    """periodic memory reset: empty the replay buffer every --memory-reset-interval steps; unset = on for plad only"""
    memory_reset_interval: Optional[int] = None
    """env steps between memory resets; None = the reading's (text: 20000, reference: 20% of --total-timesteps)"""
    collection_after_reset: Optional[int] = None
    """new transitions collected (with the current policy) after a reset before gradient steps resume; None = the
    reading's (text: 5000, reference: 10000)"""
    collection_counts_steps: tyro.conf.DisallowNone[Optional[bool]] = None
    """the post-reset collection is part of the run's env steps, with gradient steps paused (Table 7);
    --no-collection-counts-steps: it is extra env steps taken at the reset, outside the step counter, and
    training goes on at the next step as if nothing paused (the reference code); unset = the reading's (text: on,
    reference: off)"""
    dwr: tyro.conf.DisallowNone[Optional[bool]] = None
    """dynamic weight rescaling of the hidden layers in every forward pass; unset = on for plad only"""
    dwr_form: Optional[Literal["weights", "layernorm"]] = None
    """weights: DWR as Eq. 4 prints it, standardizing each hidden kernel's unpruned weights; layernorm: a LayerNorm
    (learned scale and bias) on each hidden layer's pre-activation, before the activation (the reference code);
    None = the reading's (text: weights, reference: layernorm)"""
    dwr_gain: Literal["fan-in", "none"] = "fan-in"
    """--dwr-form weights: fan-in scales DWR's unit-variance weights by 1/sqrt(density*fan_in); none: Eq. 4 as printed"""
    dwr_eps: float = 1e-5
    """epsilon of Eq. 4 (--dwr-form weights) or of the LayerNorm's variance (--dwr-form layernorm)"""
    dwr_heads: bool = False
    """--dwr-form weights: also rescale the output layers (actor mean/log-std, Q head); by default only masked"""

    # Evaluation, logging, saving
    eval_freq: int = 5000
    """env steps between evaluations of the deterministic policy (0: off)"""
    eval_episodes: int = 10
    """episodes per evaluation, run in parallel on a separate, separately seeded env"""
    log_freq: int = 1000
    """env steps between TensorBoard loss/SPS scalars (each costs a device sync)"""
    progress_freq: int = 5000
    """env steps between progress lines on the console"""
    track_wsr_freq: int = 5000
    """k of Eq. 2: env steps between Weight Shrinkage Ratio measurements (0: off)"""
    checkpoint_freq: int = 0
    """env steps between checkpoints in runs/{run_name}/checkpoints/ (0: off)"""
    save_model: bool = False
    """save the final actor and critics, masked and rescaled, to runs/{run_name}/{exp_name}.cleanrl_model"""
    keep_checkpoints: int = 0
    """parameter checkpoints kept on disk, newest first (0: all, as wsr_probe.py needs); the buffer is kept once"""
    runs_dir: str = "runs"
    """folder under which runs/{run_name} is created"""
    run_name: Optional[str] = None
    """the run's folder name; None = {env_id}__{exp_name}__{method}{sparsity}__{seed}__{unix time}. An existing
    folder is refused unless --resume"""
    resume: Optional[str] = None
    """continue a run from its newest complete checkpoint (a run folder) or from one checkpoint file; its
    arguments come from the checkpoint: only --total-timesteps and logging/output flags may be given"""


def gradient_steps_in_run(args: Args) -> int:
    """How many gradient steps a run takes (for the methods without topology updates): one per env step after
    --learning-starts, except the steps after a memory reset while the buffer holds fewer than
    --collection-after-reset transitions (Table 7's counted collection pauses --collection-after-reset steps
    per reset; the reference code's extra steps refill the buffer at once)."""
    steps = max(0, args.total_timesteps - args.learning_starts)
    if not args.memory_reset:
        return steps
    need = max(args.collection_after_reset, 1)  # the loop's rule: rb.size >= max(--collection-after-reset, 1)
    fresh = 0 if args.collection_counts_steps else args.collection_after_reset  # in the buffer at the reset's step
    paused = max(0, need - fresh)
    for reset in range(args.memory_reset_interval, args.total_timesteps, args.memory_reset_interval):
        first, last = max(reset, args.learning_starts + 1), min(reset + paused - 1, args.total_timesteps)
        steps -= max(0, last - first + 1)
    return steps


def resolve_args(args: Args) -> Args:
    """Fill method-dependent defaults and reject bad input with one line naming the flag.
    Nothing is written before this returns."""

    def fail(msg: str):
        raise SystemExit(f"error: {msg}")

    args = dataclasses.replace(args)  # the caller's object is left as it was
    if args.plad_reading is not None and args.plad_reading not in ("text", "reference"):
        fail(f"--plad-reading must be text or reference, got {args.plad_reading!r}")
    if args.plad_reading is None:
        args.plad_reading = DEFAULT_PLAD_READING if args.prune_method == "plad" else "text"
    elif args.plad_reading == "reference" and args.prune_method not in DENSE_TO_SPARSE + ("dense",):
        fail(f"--plad-reading reference sets a pruning schedule and PlaD's components, for --prune-method "
             f"{', '.join(DENSE_TO_SPARSE)} or dense, not {args.prune_method}")
    if args.total_timesteps > 0:  # (a bad value is refused below)
        for name, value in plad_reading_defaults(args.plad_reading, args.total_timesteps).items():
            if getattr(args, name) is None:
                setattr(args, name, value)

    try:
        spec = gym.spec(args.env_id)
    except gym.error.Error:
        fail(f"--env-id {args.env_id!r} is not a registered gymnasium env (e.g. HalfCheetah-v4, Hopper-v4, Walker2d-v4, Ant-v4)")
    if "mujoco" not in str(spec.entry_point):
        fail(f"--env-id {args.env_id!r} is not a MuJoCo env; allowed: gymnasium MuJoCo ids such as Hopper-v4, Ant-v4")
    for name in ("total_timesteps", "buffer_size", "batch_size", "prune_freq", "memory_reset_interval", "hidden_dim", "eval_episodes", "log_freq", "progress_freq"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    for name in ("learning_starts", "collection_after_reset", "eval_freq", "track_wsr_freq", "checkpoint_freq"):
        if getattr(args, name) < 0:
            fail(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not 0.0 < args.tau <= 1.0:
        fail(f"--tau must be in (0, 1], got {args.tau}")
    if not 0.0 <= args.gamma <= 1.0:
        fail(f"--gamma must be in [0, 1], got {args.gamma}")

    try:
        args.target_sparsity, args.prune_start, args.prune_end = cp.resolve_schedule(
            args.prune_method, args.target_sparsity, args.total_timesteps, args.prune_start, args.prune_end)
    except ValueError as e:
        fail(str(e))
    rlx2 = args.prune_method == "rlx2"
    if args.mask_update_freq is None:
        args.mask_update_freq = 10_000 if rlx2 else 1000
    if args.mask_update_end is None:
        args.mask_update_end = args.total_timesteps - args.learning_starts if rlx2 else int(0.8 * args.total_timesteps)
    if not 0.0 < args.drop_fraction < 1.0:
        fail(f"--drop-fraction must be in (0, 1), got {args.drop_fraction}")
    if args.mask_update_freq <= 0:
        fail(f"--mask-update-freq must be a positive integer, got {args.mask_update_freq}")
    if args.prune_method in DYNAMIC_TOPOLOGY and not 0 < args.mask_update_end <= args.total_timesteps:
        fail(f"--mask-update-end must be in (0, --total-timesteps={args.total_timesteps}], got {args.mask_update_end}")
    if not rlx2 and (args.nstep not in (None, 1) or args.nstep_delay not in (None, 0) or args.dynamic_buffer):
        fail("--nstep, --nstep-delay and --dynamic-buffer are RLx2's; use them with --prune-method rlx2")
    args.nstep = (3 if rlx2 else 1) if args.nstep is None else args.nstep
    args.nstep_delay = (300_000 if rlx2 else 0) if args.nstep_delay is None else args.nstep_delay
    args.dynamic_buffer = rlx2 if args.dynamic_buffer is None else args.dynamic_buffer
    if args.nstep < 1 or args.nstep_delay < 0:
        fail(f"--nstep must be >= 1 and --nstep-delay >= 0, got {args.nstep} and {args.nstep_delay}")
    if not 0.0 < args.buffer_drop_fraction < 1.0:
        fail(f"--buffer-drop-fraction must be in (0, 1), got {args.buffer_drop_fraction}")
    if args.buffer_adjust_interval <= 0 or args.buffer_min_size <= 0:
        fail("--buffer-adjust-interval and --buffer-min-size must be positive integers")
    if args.memory_reset is None:
        args.memory_reset = args.prune_method == "plad"
    if args.dwr is None:
        args.dwr = args.prune_method == "plad"
    if args.memory_reset and not args.collection_counts_steps and args.memory_reset_interval <= args.collection_after_reset:
        print(f"warning: --collection-after-reset ({args.collection_after_reset}) is not below --memory-reset-interval "
              f"({args.memory_reset_interval}): every reset refills more transitions than the run takes between resets "
              f"(the reference reading's interval is 20% of --total-timesteps; give a smaller --collection-after-reset "
              f"or a longer run)")
    if args.memory_reset and args.collection_counts_steps and args.memory_reset_interval <= args.collection_after_reset:
        fail(f"--memory-reset-interval ({args.memory_reset_interval}) must be larger than --collection-after-reset ({args.collection_after_reset})")
    if not (np.isfinite(args.target_entropy_scale) and args.target_entropy_scale >= 0.0):
        fail(f"--target-entropy-scale must be a finite number >= 0, got {args.target_entropy_scale}")
    if args.dwr_heads and args.dwr_form != "weights":
        fail("--dwr-heads rescales output kernels, which only --dwr-form weights does; drop it with --dwr-form layernorm")
    if args.schedule_clock == "grad" and args.prune_method not in DENSE_TO_SPARSE + ("dense",):
        fail(f"--schedule-clock grad applies to the pruning schedule of {', '.join(DENSE_TO_SPARSE)}, "
             f"not to --prune-method {args.prune_method}")
    if args.schedule_clock == "grad" and args.prune_method in DENSE_TO_SPARSE:
        most = gradient_steps_in_run(args)
        reached = cp.polynomial_sparsity(min(most, args.prune_end), args.target_sparsity, args.prune_start, args.prune_end)
        if reached < args.target_sparsity - 5e-4:  # (the reference reading at 1M: 0.9 to four decimals, no warning)
            paused = most < args.total_timesteps - args.learning_starts
            print(f"warning: --schedule-clock grad: {most} gradient steps happen"
                  f"{' (updates pause after each memory reset while the buffer refills)' if paused else ''}, before "
                  f"--prune-end ({args.prune_end}); the schedule reaches sparsity {reached:.4f} of the target "
                  f"{args.target_sparsity}")
    if args.batch_size > args.buffer_size:
        fail(f"--batch-size ({args.batch_size}) must not exceed --buffer-size ({args.buffer_size})")
    positive = {"policy-lr": args.policy_lr, "q-lr": args.q_lr, "dwr-eps": args.dwr_eps, "alpha": args.alpha}
    periodic = {"eval-freq": args.eval_freq, "checkpoint-freq": args.checkpoint_freq, "track-wsr-freq": args.track_wsr_freq}
    try:
        for warning in cp.check_run_flags(args.total_timesteps, args.learning_starts, args.buffer_size, args.memory_reset,
                                          args.collection_after_reset, positive, periodic):
            print(warning)
    except ValueError as e:
        fail(str(e))
    if args.keep_checkpoints < 0:
        fail(f"--keep-checkpoints must be >= 0, got {args.keep_checkpoints}")
    return args


# --- TensorBoard (tensorboard's own event writer; no torch, no tensorflow) ------------
class SummaryWriter:
    def __init__(self, log_dir: str):
        self._writer = EventFileWriter(log_dir)

    def add_scalar(self, tag: str, value: float, step: int):
        summary = summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag=tag, simple_value=float(value))])
        self._writer.add_event(event_pb2.Event(wall_time=time.time(), step=int(step), summary=summary))

    def add_text(self, tag: str, text: str, step: int = 0):
        value = summary_pb2.Summary.Value(
            tag=tag,
            metadata=text_metadata.create_summary_metadata(display_name=None, description=None),
            tensor=tensor_util.make_tensor_proto(np.array(text, dtype=object)),
        )
        self._writer.add_event(event_pb2.Event(wall_time=time.time(), step=step, summary=summary_pb2.Summary(value=[value])))

    def purge_from(self, step: int):
        """A resumed run: TensorBoard drops the events of earlier sessions at `step` and after
        (a SessionLog START event, the mechanism of torch's SummaryWriter(purge_step=...))."""
        self._writer.add_event(event_pb2.Event(wall_time=time.time(), step=int(step),
                                               session_log=event_pb2.SessionLog(status=event_pb2.SessionLog.START)))

    def flush(self):
        self._writer.flush()

    def close(self):
        self._writer.close()


def format_duration(seconds: float) -> str:
    """'1h02m03s' (or '2m03s') for the progress line."""
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


def make_env(env_id: str, seed: int) -> gym.Env:
    env = gym.make(env_id)
    env = gym.wrappers.RecordEpisodeStatistics(env)
    env.action_space.seed(seed)
    return env


# --- Networks -------------------------------------------------------------------------
ACTIVATIONS = {"relu": nn.relu, "leaky_relu": nn.leaky_relu, "sigmoid": nn.sigmoid}
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
ACTOR_HEADS = ("fc_mean", "fc_logstd")  # output layers, left out of DWR unless --dwr-heads
CRITIC_HEADS = ("qf1/fc3", "qf2/fc3")
WSR_MEMBERS = {"actor": (), "critic": ("qf1", "qf2")}  # the critic's model WSR: averaged over the twins


def hidden_layer(module: nn.Module, x, name: str):
    """Dense, then (with --dwr-form layernorm: DWR as the reference code implements it) a
    LayerNorm with learned scale and bias on the pre-activation, then the activation. The
    LayerNorm is named "ln1"/"ln2" beside the kernel "fc1"/"fc2", so without it the parameter
    tree (and every layer name) is the plain MLP's."""
    x = nn.Dense(module.hidden_dim, name=f"fc{name}")(x)
    if module.layer_norm:
        x = nn.LayerNorm(epsilon=module.ln_eps, name=f"ln{name}")(x)
    return ACTIVATIONS[module.activation](x)


class QNetwork(nn.Module):
    hidden_dim: int
    activation: str
    layer_norm: bool = False
    ln_eps: float = 1e-5

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], -1)
        x = hidden_layer(self, hidden_layer(self, x, "1"), "2")
        return nn.Dense(1, name="fc3")(x).squeeze(-1)


class Actor(nn.Module):
    action_dim: int
    hidden_dim: int
    activation: str
    layer_norm: bool = False
    ln_eps: float = 1e-5

    @nn.compact
    def __call__(self, obs):
        x = hidden_layer(self, hidden_layer(self, obs, "1"), "2")
        mean = nn.Dense(self.action_dim, name="fc_mean")(x)
        log_std = jnp.tanh(nn.Dense(self.action_dim, name="fc_logstd")(x))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return mean, log_std


# --- Replay buffer: preallocated numpy arrays ------------------------------------------
class Batch(NamedTuple):
    """A minibatch. One-step: rewards, terminations, episode_ends (B,), next_obs (B, obs).
    n-step (RLx2): the n consecutive transitions from each sampled one, (B, n) and (B, n, obs)."""
    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminations: np.ndarray
    episode_ends: np.ndarray


class ReplayBuffer:
    """Preallocated numpy arrays used as a ring: the live data are the `size` entries written
    just before `ptr`, oldest first. A memory reset empties it; RLx2's dynamic buffer drops
    its oldest part."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, seed: int):
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.policy_actions = np.zeros((capacity, action_dim), np.float32)  # the behaviour policy's mean action
        self.rewards = np.zeros(capacity, np.float32)
        self.terminations = np.zeros(capacity, np.float32)
        self.episode_ends = np.zeros(capacity, np.float32)  # terminated or truncated: n-step returns stop here
        self.rng = np.random.default_rng(seed)
        self.written, self.size = 0, 0  # transitions ever added; live ones (the newest `size`)

    FIELDS = ("obs", "next_obs", "actions", "policy_actions", "rewards", "terminations", "episode_ends")

    def clear(self):
        """Memory reset (Section 5): the buffer is emptied; the arrays are reused."""
        self.size = 0

    def drop_oldest(self, fraction: float):
        """RLx2's dynamic buffer: forget the oldest `fraction` of the live data."""
        self.size -= int(fraction * self.size)

    @property
    def ptr(self) -> int:
        """The slot of the next write: the n-th transition ever added lives in slot n % capacity."""
        return self.written % self.capacity

    def add(self, obs, action, reward, next_obs, terminated, episode_end, policy_action):
        i = self.ptr
        self.obs[i], self.actions[i], self.rewards[i], self.next_obs[i] = obs, action, reward, next_obs
        self.terminations[i], self.episode_ends[i], self.policy_actions[i] = terminated, episode_end, policy_action
        self.written += 1
        self.size = min(self.size + 1, self.capacity)

    def rows(self, first: int, last: int) -> dict:
        """The transitions added as the first..last-1 ever, for a checkpoint: views of the arrays,
        so [first, last) must not wrap around the ring (see ring_pieces)."""
        start = first % self.capacity
        assert last - first <= self.capacity - start, "a range that wraps around the ring"
        return {"first": np.int64(first), "last": np.int64(last),
                **{k: getattr(self, k)[start:start + last - first] for k in self.FIELDS}}

    def write_rows(self, rows: dict):
        """Put back transitions saved by `rows` (in the order they were added)."""
        slots = np.arange(int(rows["first"]), int(rows["last"])) % self.capacity
        for k in self.FIELDS:
            getattr(self, k)[slots] = rows[k]

    def _slots(self, offsets: np.ndarray) -> np.ndarray:
        """Array slots of live entries counted from the oldest (offset 0)."""
        return (self.ptr - self.size + offsets) % self.capacity

    def sample(self, batch_size: int, nstep: int = 1, rng: Optional[np.random.Generator] = None) -> Batch:
        """A uniform minibatch of live transitions (n consecutive ones each for nstep > 1), drawn
        with the buffer's own generator unless `rng` is given (diagnostics draw with their own, so
        that logging them leaves the training batches unchanged)."""
        start = (self.rng if rng is None else rng).integers(0, self.size - nstep + 1, batch_size)
        if nstep == 1:
            i = self._slots(start)
            return Batch(self.obs[i], self.actions[i], self.rewards[i], self.next_obs[i], self.terminations[i],
                         self.episode_ends[i])
        i = self._slots(start[:, None] + np.arange(nstep))
        return Batch(self.obs[i[:, 0]], self.actions[i[:, 0]], self.rewards[i], self.next_obs[i], self.terminations[i],
                     self.episode_ends[i])

    def oldest(self, k: int):
        """Observations, actions and behaviour mean actions of the (up to) k oldest transitions."""
        i = self._slots(np.arange(min(k, self.size)))
        return self.obs[i], self.actions[i], self.policy_actions[i]


POLICY_DISTANCE_K = 256  # App. B.2: K = the batch size
RLX2_DISTANCE_K = 2048  # RLx2 checks its oldest 8 batches


def policy_distance(policy_actions: np.ndarray, buffer_actions: np.ndarray) -> float:
    """App. B.2: D(B, phi) = 1/K sum over OldK(B) of ||pi(s_i; phi) - a_i||_2, with pi the
    deterministic (mean) action of the current policy."""
    return float(np.mean(np.linalg.norm(policy_actions - buffer_actions, axis=-1)))


def rlx2_buffer_distance(policy_actions: np.ndarray, behaviour_actions: np.ndarray, action_scale: np.ndarray) -> float:
    """RLx2's distance for its dynamic buffer: half the mean squared difference between the
    current and the behaviour policy's mean actions, in units of the action range's half-width."""
    return float(np.mean(np.square((policy_actions - behaviour_actions) / action_scale)) / 2)


def nstep_horizon(episode_ends):
    """Which of the n consecutive transitions of each of B rows are inside the n-step horizon:
    those with no episode end before them."""
    return (jnp.cumsum(episode_ends, axis=1) - episode_ends) == 0


def nstep_last(episode_ends):
    """Index of the last step inside the horizon (the first episode end, or n - 1 if none); the
    n-step target bootstraps from its next state."""
    return nstep_horizon(episode_ends).sum(axis=1) - 1


def soft_nstep_target(rewards, terminations, episode_ends, last_q, next_log_prob, alpha, gamma):
    """RLx2's multi-step soft TD target over (B, n) arrays of n consecutive transitions:
    sum_k gamma^k r_k plus the entropy bonuses -gamma^(k+1) alpha log pi(a'_k | s'_k) of the states
    reached, while no termination has happened and no episode end came before step k; then
    gamma^h last_q, with last_q = min Q'(s'_(h-1), a'_(h-1)) at the horizon's last state
    (h - 1 = nstep_last), if no termination came before it."""
    discount = gamma ** jnp.arange(rewards.shape[1])
    alive = jnp.cumprod(1.0 - terminations, axis=1)  # no termination up to and including step k
    alive_before = jnp.concatenate([jnp.ones_like(alive[:, :1]), alive[:, :-1]], axis=1)
    in_horizon = nstep_horizon(episode_ends)
    returns = jnp.sum(in_horizon * discount * (alive_before * rewards - alive * gamma * alpha * next_log_prob), axis=1)
    last = nstep_last(episode_ends)
    alive_at_last = jnp.take_along_axis(alive, last[:, None], axis=1)[:, 0]
    return returns + alive_at_last * gamma ** (last + 1) * last_q


def adjust_dynamic_buffer(rb: ReplayBuffer, policy_mean_action, action_scale: np.ndarray, args) -> float:
    """RLx2's dynamic buffer check: if the oldest data is further than --buffer-threshold from
    the current policy (and the buffer holds more than --buffer-min-size), drop its oldest
    --buffer-drop-fraction. Returns the distance."""
    oldest_obs, _, behaviour_actions = rb.oldest(RLX2_DISTANCE_K)
    distance = rlx2_buffer_distance(policy_mean_action(oldest_obs), behaviour_actions, action_scale)
    if distance > args.buffer_threshold and rb.size > args.buffer_min_size:
        rb.drop_oldest(args.buffer_drop_fraction)
    return distance


# --- PlaD, part 3: dynamic weight rescaling (DWR). Eq. 4 on the weights here (and in
# common_prune.dwr); --dwr-form layernorm is the LayerNorm inside the networks (hidden_layer).
# Parts 1 (memory reset) and 2 (iterative magnitude pruning) are steps of the training loop.
def used_weights(raw: dict, net_masks: dict, heads: tuple, args: Args) -> dict:
    """The weights a network computes with (masks, and Eq. 4's DWR with --dwr --dwr-form weights;
    heads only masked by default; --dwr-form layernorm acts inside the network, not on the weights).
    Every raw tree this script holds is 0 where its mask is (re-masked after every optimizer step,
    Polyak update, prune and topology update), so the masking itself is not repeated here."""
    rescale = args.dwr and args.dwr_form == "weights"
    return cp.used_weights(raw, net_masks, rescale, args.dwr_eps, args.dwr_gain, () if args.dwr_heads else heads,
                           masked=True)


class SACState(NamedTuple):
    actor_params: dict  # raw weights: what the optimizer updates and magnitude pruning scores
    critic_params: dict  # {"qf1": ..., "qf2": ...}
    target_params: dict
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    log_alpha: jax.Array
    alpha_opt_state: optax.OptState
    key: jax.Array


class PerNetwork(NamedTuple):
    """One tree per network, shaped like its parameters: the masks (Eq. 3), each kernel's
    target density, or each kernel's count of kept weights."""
    actor: dict
    critic: dict  # one tree for {"qf1", "qf2"}; the target critics share the critics' masks


def save_atomic(path: str, data):
    """Write `data` (bytes, or a function that writes to a file object) to a temporary file in the
    same folder, fsync, then rename: never a half-written file. On failure (disk full, unwritable
    folder) the temporary file is removed and whatever `path` held before is left as it was."""
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "wb") as f:
            data(f) if callable(data) else f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def ring_pieces(first: int, last: int, capacity: int) -> list:
    """[first, last) split where it wraps around a ring of `capacity` slots: each piece is one
    contiguous slice of the arrays (written without a copy)."""
    pieces = []
    while first < last:
        end = min(last, (first // capacity + 1) * capacity)
        pieces.append((first, end))
        first = end
    return pieces


class SAC(NamedTuple):
    """The initial state and masks, and the jitted functions of one configured SAC agent."""
    state: SACState
    masks: PerNetwork
    target_density: PerNetwork  # each network's per-kernel density at the target sparsity
    act: callable
    act_deterministic: callable
    update: callable
    prune: callable
    topology_update: callable
    used_weights_of: callable
    diagnostics: callable
    target_entropy: float  # of the autotuned temperature


def make_sac(args: Args, obs_dim: int, action_dim: int, action_scale: np.ndarray, action_bias: np.ndarray) -> SAC:
    """Networks, optimizers, masks and the jitted SAC functions for `args` (resolved)."""
    sparse = args.prune_method != "dense"
    action_scale, action_bias = jnp.asarray(action_scale, jnp.float32), jnp.asarray(action_bias, jnp.float32)

    # Networks and optimizers
    key = jax.random.PRNGKey(args.seed)
    key, actor_key, qf1_key, qf2_key = jax.random.split(key, 4)
    layer_norm = args.dwr and args.dwr_form == "layernorm"  # DWR as the reference code implements it
    actor = Actor(action_dim, args.hidden_dim, args.activation, layer_norm, args.dwr_eps)
    qf = QNetwork(args.hidden_dim, args.activation, layer_norm, args.dwr_eps)
    dummy_obs, dummy_act = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
    actor_params = actor.init(actor_key, dummy_obs)
    critic_params = {"qf1": qf.init(qf1_key, dummy_obs, dummy_act), "qf2": qf.init(qf2_key, dummy_obs, dummy_act)}
    actor_tx, critic_tx = optax.adam(args.policy_lr), optax.adam(args.q_lr)
    alpha_tx = optax.adam(args.q_lr)
    # autotuned temperature starts at 1.0 (log alpha = 0), as in CleanRL, SB3 and jaxrl
    log_alpha = jnp.array(0.0 if args.autotune else np.log(args.alpha), jnp.float32)
    target_entropy = -args.target_entropy_scale * action_dim
    # Masks (Eq. 3). Each network's ERK is solved on its own tree; on the twin-critic tree it
    # equals the per-critic solve (duplicating every layer leaves the ERK epsilon unchanged).
    distribution = cp.SPARSITY_DISTRIBUTIONS[args.sparsity_distribution]
    target_density = PerNetwork(distribution(actor_params, args.target_sparsity), distribution(critic_params, args.target_sparsity))
    if args.prune_method in SPARSE_TO_SPARSE:  # sparse at the target from the start
        counts = [cp.target_counts(d, cp.init_masks(p), 1, 0, 1) for d, p in zip(target_density, (actor_params, critic_params))]
        if args.prune_method == "rlx2":  # RLx2 keeps the largest initial weights
            masks = PerNetwork(*(cp.magnitude_prune(p, cp.init_masks(p), c) for p, c in zip((actor_params, critic_params), counts)))
        else:  # static sparse (Lee et al. 2019, as the paper uses it), SET, RigL: a random mask
            mask_key_a, mask_key_c = jax.random.split(jax.random.fold_in(key, 3))
            masks = PerNetwork(cp.random_masks(mask_key_a, actor_params, counts[0]), cp.random_masks(mask_key_c, critic_params, counts[1]))
        actor_params, critic_params = cp.apply_masks(actor_params, masks.actor), cp.apply_masks(critic_params, masks.critic)
    elif sparse or (args.dwr and args.dwr_form == "weights"):  # dense-to-sparse: all ones at the start
        masks = PerNetwork(cp.init_masks(actor_params), cp.init_masks(critic_params))
    else:  # plain dense SAC: no masks at all
        masks = PerNetwork(*(jax.tree_util.tree_map(lambda _: None, p) for p in (actor_params, critic_params)))

    state = SACState(actor_params, critic_params, critic_params, actor_tx.init(actor_params),
                     critic_tx.init(critic_params), log_alpha, alpha_tx.init(log_alpha), key)

    used = functools.partial(used_weights, args=args)

    def sample_action(mean, log_std, key):
        """Tanh-squashed Gaussian action and its log-probability."""
        std = jnp.exp(log_std)
        x = mean + std * jax.random.normal(key, mean.shape)
        y = jnp.tanh(x)
        log_prob = -0.5 * jnp.square((x - mean) / std) - log_std - 0.5 * jnp.log(2 * jnp.pi)
        log_prob = log_prob - jnp.log(action_scale * (1 - jnp.square(y)) + 1e-6)
        return y * action_scale + action_bias, log_prob.sum(-1)

    @jax.jit
    def act(acting_weights, obs, key, step):
        """A sampled action, and the policy's mean action (stored for RLx2's buffer distance)."""
        mean, log_std = actor.apply(acting_weights, obs)
        action = sample_action(mean, log_std, jax.random.fold_in(key, step))[0]
        return action, jnp.tanh(mean) * action_scale + action_bias

    @jax.jit
    def act_deterministic(acting_weights, obs):
        mean, _ = actor.apply(acting_weights, obs)
        return jnp.tanh(mean) * action_scale + action_bias

    def soft_td_target(state: SACState, masks: PerNetwork, batch: Batch, key: jax.Array):
        """Eq. 1 with SAC's entropy term, from the target critics. For an n-step batch (RLx2):
        the soft n-step return, i.e. the next n rewards and entropy bonuses, cut at a termination
        or an episode's end, then the bootstrap from the last state reached."""
        alpha = jnp.exp(state.log_alpha)
        next_mean, next_log_std = actor.apply(used(state.actor_params, masks.actor, ACTOR_HEADS), batch.next_obs)
        next_actions, next_log_prob = sample_action(next_mean, next_log_std, key)
        target_p = used(state.target_params, masks.critic, CRITIC_HEADS)
        min_q = lambda o, a: jnp.minimum(qf.apply(target_p["qf1"], o, a), qf.apply(target_p["qf2"], o, a))  # noqa: E731
        if batch.rewards.ndim == 1:
            next_q = min_q(batch.next_obs, next_actions)
            return batch.rewards + (1.0 - batch.terminations) * args.gamma * (next_q - alpha * next_log_prob)
        # n-step: the entropy bonus needs log pi at every state reached, Q' only at the last one
        last = nstep_last(batch.episode_ends)[:, None, None]
        at_last = lambda x: jnp.take_along_axis(x, last, axis=1)[:, 0]  # noqa: E731
        last_q = min_q(at_last(batch.next_obs), at_last(next_actions))
        return soft_nstep_target(batch.rewards, batch.terminations, batch.episode_ends, last_q, next_log_prob,
                                 alpha, args.gamma)

    def critic_loss(critic_used: dict, batch: Batch, td_target: jax.Array):
        q1 = qf.apply(critic_used["qf1"], batch.obs, batch.actions)
        q2 = qf.apply(critic_used["qf2"], batch.obs, batch.actions)
        l1, l2 = jnp.mean(jnp.square(q1 - td_target)), jnp.mean(jnp.square(q2 - td_target))
        return l1 + l2, (l1, l2, q1.mean(), q2.mean())

    def actor_loss(actor_used: dict, critic_used: dict, batch: Batch, alpha: jax.Array, key: jax.Array):
        """Maximize min Q - alpha * log pi."""
        mean, log_std = actor.apply(actor_used, batch.obs)
        actions, log_prob = sample_action(mean, log_std, key)
        q = jnp.minimum(qf.apply(critic_used["qf1"], batch.obs, actions), qf.apply(critic_used["qf2"], batch.obs, actions))
        return jnp.mean(alpha * log_prob - q), log_prob

    @jax.jit
    def update(state: SACState, masks: PerNetwork, batch: Batch):
        """One SAC gradient step: both critics, actor, temperature, Polyak target, masking."""
        key, next_key, pi_key = jax.random.split(state.key, 3)
        alpha = jnp.exp(state.log_alpha)

        # Critics: regress both on the soft Bellman target
        td_target = soft_td_target(state, masks, batch, next_key)
        (_, (qf1_loss, qf2_loss, q1_mean, q2_mean)), grads = jax.value_and_grad(
            lambda raw: critic_loss(used(raw, masks.critic, CRITIC_HEADS), batch, td_target), has_aux=True
        )(state.critic_params)
        updates, critic_opt_state = critic_tx.update(grads, state.critic_opt_state)
        # Pruned weights stay exactly 0 after every optimizer step (Adam moments may not be 0)
        critic_params = cp.apply_masks(optax.apply_updates(state.critic_params, updates), masks.critic)

        # Actor, under the updated critics
        critic_used = used(critic_params, masks.critic, CRITIC_HEADS)
        (actor_loss_value, log_prob), grads = jax.value_and_grad(
            lambda raw: actor_loss(used(raw, masks.actor, ACTOR_HEADS), critic_used, batch, alpha, pi_key),
            has_aux=True,
        )(state.actor_params)
        updates, actor_opt_state = actor_tx.update(grads, state.actor_opt_state)
        actor_params = cp.apply_masks(optax.apply_updates(state.actor_params, updates), masks.actor)

        # Temperature: keep the policy's entropy near the target, -scale * dim(A)
        log_alpha, alpha_opt_state, alpha_loss = state.log_alpha, state.alpha_opt_state, jnp.zeros(())
        if args.autotune:
            entropy_gap = jax.lax.stop_gradient(log_prob + target_entropy)
            alpha_loss, grad = jax.value_and_grad(lambda la: -jnp.mean(la * entropy_gap))(state.log_alpha)
            updates, alpha_opt_state = alpha_tx.update(grad, state.alpha_opt_state)
            log_alpha = optax.apply_updates(state.log_alpha, updates)

        # Polyak target update every step; the target critics share the critics' masks
        target_params = cp.apply_masks(optax.incremental_update(critic_params, state.target_params, args.tau), masks.critic)

        new_state = SACState(actor_params, critic_params, target_params, actor_opt_state, critic_opt_state,
                             log_alpha, alpha_opt_state, key)
        info = {"losses/qf1_loss": qf1_loss, "losses/qf2_loss": qf2_loss, "losses/qf1_values": q1_mean,
                "losses/qf2_values": q2_mean, "losses/actor_loss": actor_loss_value, "losses/alpha": jnp.exp(log_alpha),
                "losses/alpha_loss": alpha_loss}
        # Acting uses these, computed once per update (masking in the batch-1 forward is slow)
        return new_state, used(actor_params, masks.actor, ACTOR_HEADS), info

    @jax.jit
    def topology_update(state: SACState, masks: PerNetwork, batch: Batch, drop_fraction: jax.Array, key: jax.Array):
        """Baselines SET / RigL / RLx2 (RLx2 grows as RigL): drop and grow in every kernel; replaces
        the gradient step of its env step.
        Grown weights start at 0 with zeroed Adam moments, in the target critics too."""
        if args.prune_method == "set":
            ka, kc = jax.random.split(key)
            (actor_masks, actor_grown), (critic_masks, critic_grown) = (
                cp.set_update(ka, state.actor_params, masks.actor, drop_fraction),
                cp.set_update(kc, state.critic_params, masks.critic, drop_fraction))
        else:  # rigl: the gradient of this batch's losses w.r.t. the dense weights as the networks use them
            key, next_key, pi_key = jax.random.split(key, 3)
            actor_used = used(state.actor_params, masks.actor, ACTOR_HEADS)
            critic_used = used(state.critic_params, masks.critic, CRITIC_HEADS)
            td_target = soft_td_target(state, masks, batch, next_key)
            critic_grads = jax.grad(lambda p: critic_loss(p, batch, td_target)[0])(critic_used)
            actor_grads = jax.grad(lambda p: actor_loss(p, critic_used, batch, jnp.exp(state.log_alpha), pi_key)[0])(actor_used)
            (actor_masks, actor_grown), (critic_masks, critic_grown) = (
                cp.rigl_update(state.actor_params, masks.actor, actor_grads, drop_fraction),
                cp.rigl_update(state.critic_params, masks.critic, critic_grads, drop_fraction))
        actor_keep = cp.restart_multipliers(state.actor_params, actor_masks, actor_grown)
        critic_keep = cp.restart_multipliers(state.critic_params, critic_masks, critic_grown)
        mul = lambda tree, keep: jax.tree_util.tree_map(jnp.multiply, tree, keep)  # noqa: E731
        state = state._replace(
            actor_params=mul(state.actor_params, actor_keep), critic_params=mul(state.critic_params, critic_keep),
            target_params=mul(state.target_params, critic_keep),
            actor_opt_state=cp.restart_moments(actor_tx, state.actor_opt_state, actor_keep),
            critic_opt_state=cp.restart_moments(critic_tx, state.critic_opt_state, critic_keep))
        new_masks = PerNetwork(actor_masks, critic_masks)
        return state, new_masks, used(state.actor_params, new_masks.actor, ACTOR_HEADS)

    @jax.jit
    def prune(state: SACState, masks: PerNetwork, counts: PerNetwork, key: jax.Array):
        """One mask update of the schedule; the pruned weights (also of the target) are zeroed."""
        if args.prune_method == "random":
            ka, kc = jax.random.split(key)
            new_masks = PerNetwork(cp.random_prune(ka, masks.actor, counts.actor), cp.random_prune(kc, masks.critic, counts.critic))
        else:  # plad, magnitude: score the raw weights' magnitudes
            new_masks = PerNetwork(cp.magnitude_prune(state.actor_params, masks.actor, counts.actor),
                              cp.magnitude_prune(state.critic_params, masks.critic, counts.critic))
        state = state._replace(actor_params=cp.apply_masks(state.actor_params, new_masks.actor),
                               critic_params=cp.apply_masks(state.critic_params, new_masks.critic),
                               target_params=cp.apply_masks(state.target_params, new_masks.critic))
        return state, new_masks

    @jax.jit
    def used_weights_of(state: SACState, masks: PerNetwork):
        return (used(state.actor_params, masks.actor, ACTOR_HEADS),
                used(state.critic_params, masks.critic, CRITIC_HEADS))

    def preactivations(module, params, *inputs) -> dict:
        """Each hidden layer's input to its activation (after the LayerNorm, if any), by layer."""
        _, inter = module.apply(params, *inputs, capture_intermediates=True, mutable=["intermediates"])
        inter = inter["intermediates"]
        return {f"fc{i}": inter[f"ln{i}" if layer_norm else f"fc{i}"]["__call__"][0] for i in (1, 2)}

    @jax.jit
    def diagnostics(state: SACState, masks: PerNetwork, batch: Batch) -> dict:
        """What the networks compute on a batch (logged every --log-freq steps): each hidden layer's
        pre-activation RMS and its fraction of dead units (ReLU: no positive pre-activation on the
        whole batch), and the policy's entropy estimate -mean log pi."""
        actor_used, critic_used = used_weights_of(state, masks)
        out = {}
        nets = {"actor": preactivations(actor, actor_used, batch.obs),
                "critic": preactivations(qf, critic_used["qf1"], batch.obs, batch.actions)}  # qf1 stands for both
        for net, layers in nets.items():
            for name, z in layers.items():
                out[f"diagnostics/preact_rms/{net}/{name}"] = jnp.sqrt(jnp.mean(jnp.square(z)))
                out[f"diagnostics/dead_units/{net}/{name}"] = jnp.mean(jnp.all(z <= 0, axis=0))
        mean, log_std = actor.apply(actor_used, batch.obs)
        out["diagnostics/entropy"] = -jnp.mean(sample_action(mean, log_std, state.key)[1])
        return out

    return SAC(state, masks, target_density, act, act_deterministic, update, prune, topology_update, used_weights_of,
               diagnostics, target_entropy)



# --- Checkpoints and exact resume ------------------------------------------------------
# A checkpoint is runs/{run}/checkpoints/step_{N:08d}.msgpack (everything but the buffer) plus
# the buffer's rows added since the previous checkpoint, checkpoints/buffer/rows_{first}_{last}.npz,
# written first: a checkpoint's cost grows with the steps since the last one, not with the
# buffer. A checkpoint is complete when its msgpack reads and every row file it lists exists.
RESUMABLE_FLAGS = ("total_timesteps", "eval_freq", "log_freq", "progress_freq", "track_wsr_freq", "checkpoint_freq",
                   "keep_checkpoints", "save_model", "runs_dir", "run_name", "resume")  # the rest must match


def rows_range(name: str) -> tuple:
    """(first, last) of a buffer file rows_{first}_{last}.npz: the transitions first..last-1 ever added."""
    first, last = name[len("rows_"):-len(".npz")].split("_")
    return int(first), int(last)


def saved_rows_end(files: list) -> int:
    return max((rows_range(f)[1] for f in files), default=0)


def rng_state(generator: np.random.Generator) -> str:
    return json.dumps(generator.bit_generator.state)


def set_rng_state(generator: np.random.Generator, state: str):
    generator.bit_generator.state = json.loads(state)


def find_wrapper(env: gym.Env, kind: type):
    while not isinstance(env, kind):
        env = env.env
    return env


def mujoco_env_state(env: gym.Env) -> dict:
    """All that the next steps of a (wrapped) gymnasium MuJoCo env depend on: MuJoCo's full
    integration state (qpos, qvel, act, warm start, time, ...), the env's and its action space's
    RNGs, the time-limit counter and the episode statistics of the episode in progress."""
    import mujoco

    u = env.unwrapped
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    physics = np.empty(mujoco.mj_stateSize(u.model, spec))
    mujoco.mj_getState(u.model, u.data, physics, spec)
    stats = find_wrapper(env, gym.wrappers.RecordEpisodeStatistics)
    return {"physics": physics, "np_random": rng_state(u.np_random), "action_space": rng_state(u.action_space.np_random),
            "elapsed_steps": find_wrapper(env, gym.wrappers.TimeLimit)._elapsed_steps,
            "episode_return": float(stats.episode_returns), "episode_length": int(stats.episode_lengths)}


def restore_mujoco_env_state(env: gym.Env, saved: dict):
    import mujoco

    u = env.unwrapped
    mujoco.mj_setState(u.model, u.data, np.asarray(saved["physics"]), mujoco.mjtState.mjSTATE_INTEGRATION)
    set_rng_state(u.np_random, saved["np_random"])
    set_rng_state(u.action_space.np_random, saved["action_space"])
    find_wrapper(env, gym.wrappers.TimeLimit)._elapsed_steps = int(saved["elapsed_steps"])
    stats = find_wrapper(env, gym.wrappers.RecordEpisodeStatistics)
    stats.episode_returns, stats.episode_lengths = np.float64(saved["episode_return"]), int(saved["episode_length"])


def load_checkpoint_file(path: str) -> dict:
    """A checkpoint's dict; ValueError (one line) if it cannot be read, is of another format, or
    misses a buffer file it lists."""
    try:
        with open(path, "rb") as f:
            ckpt = serialization.msgpack_restore(f.read())
    except Exception as e:  # noqa: BLE001 - a truncated or corrupt file: the same one-line answer
        raise ValueError(f"checkpoint {path} cannot be read ({type(e).__name__}: truncated or corrupt)")
    if ckpt.get("algorithm") != "sac" or ckpt.get("format_version") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path} is format {ckpt.get('format_version')!r} of {ckpt.get('algorithm')!r}; "
                         f"--resume reads format {CHECKPOINT_FORMAT} of 'sac'")
    missing = [f for f in ckpt["buffer"]["files"] if not os.path.exists(os.path.join(os.path.dirname(path), "buffer", f))]
    if missing:
        raise ValueError(f"checkpoint {path} misses its buffer file(s) {', '.join(missing)}")
    return ckpt


def newest_complete_checkpoint(resume: str):
    """(path, checkpoint) of --resume: that file, or the newest complete checkpoint of a run
    folder (an incomplete newer one is skipped with a warning). SystemExit if there is none."""
    if os.path.isfile(resume):
        try:
            return resume, load_checkpoint_file(resume)
        except ValueError as e:
            raise SystemExit(f"error: --resume: {e}")
    ckpt_dir = os.path.join(resume, "checkpoints")
    paths = sorted(glob.glob(os.path.join(ckpt_dir, "step_*.msgpack")), reverse=True)
    for path in paths:
        try:
            return path, load_checkpoint_file(path)
        except ValueError as e:
            if "format" in str(e) and "cannot be read" not in str(e):
                raise SystemExit(f"error: --resume: {e}")
            print(f"warning: skipping {e}; trying the previous checkpoint", flush=True)
    raise SystemExit(f"error: --resume {resume!r}: no complete checkpoint (a run folder with checkpoints/step_*.msgpack "
                     "written with --checkpoint-freq, or one checkpoint file)")


def resume_args(given: Args, stored: dict) -> Args:
    """The run's own arguments from its checkpoint; of the flags given now, only those in
    RESUMABLE_FLAGS may differ (a flag left at its default takes the checkpoint's value)."""
    defaults = asdict(Args())
    known = {f.name for f in dataclasses.fields(Args)}
    unknown = set(stored) - known
    if unknown:
        raise SystemExit(f"error: --resume: the checkpoint was written by a version with other flags ({', '.join(sorted(unknown))})")
    merged = {"plad_reading": "text", **stored}  # (older checkpoints: their unset flags had the text's values)
    for name, value in asdict(given).items():
        if value == defaults[name] or value == stored.get(name, defaults[name]):
            continue
        if name not in RESUMABLE_FLAGS:
            raise SystemExit(f"error: --resume: --{name.replace('_', '-')} {value} differs from the run's "
                             f"{stored.get(name)!r}; only --total-timesteps and logging/output flags may change")
        merged[name] = value
    merged["resume"] = given.resume
    return Args(**merged)


def default_run_name(args: Args) -> str:
    """{env}__{exp}__{method}{sparsity}__{seed}__{unix time}: says which method a folder holds."""
    method = args.prune_method if args.prune_method == "dense" else f"{args.prune_method}{args.target_sparsity:g}"
    return f"{args.env_id}__{args.exp_name}__{method}__{args.seed}__{int(time.time())}"


def make_run_dir(args: Args) -> str:
    """Create the run's folder: --run-name exactly (refused if it exists), or the default name,
    with -2, -3, ... appended while that exists (mkdir is atomic, so parallel launches never clash)."""
    try:
        os.makedirs(args.runs_dir, exist_ok=True)
        if args.run_name:
            run_dir = os.path.join(args.runs_dir, args.run_name)
            try:
                os.mkdir(run_dir)
            except FileExistsError:
                raise SystemExit(f"error: --run-name {args.run_name!r}: {run_dir} exists; continue it with --resume {run_dir}")
            return run_dir
        base = os.path.join(args.runs_dir, default_run_name(args))
        for i in range(1, 10_000):
            run_dir = base if i == 1 else f"{base}-{i}"
            try:
                os.mkdir(run_dir)
                return run_dir
            except FileExistsError:
                continue
    except OSError as e:
        raise SystemExit(f"error: --runs-dir {args.runs_dir!r} is not a writable folder ({e.strerror})")
    raise SystemExit(f"error: --runs-dir {args.runs_dir!r}: no free run folder name for {base}")


class StopRequest:
    """SIGTERM, SIGINT (Ctrl-C), SIGUSR1 and SIGUSR2 (what SLURM and submitit send before a time
    limit or a preemption) ask the run to stop after the current step, with a checkpoint; a second
    signal exits at once."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1, signal.SIGUSR2)

    def __init__(self):
        self.signum = None
        self.previous = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS}

    def _handle(self, signum, frame):
        if self.signum is not None:
            os._exit(128 + signum)
        self.signum = signum

    def restore(self):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)


EXIT_STOPPED = 75  # stopped by a signal after writing a checkpoint: resume it (EX_TEMPFAIL)
EXIT_NONFINITE = 3  # a loss or a parameter became NaN or infinite: the last good checkpoint is kept


def main(args: Args) -> str:
    """Train one run (or continue one with --resume); returns its folder."""
    stop = StopRequest()  # from here on, a stop signal ends the run after a step, with a checkpoint
    try:
        return train(args, stop)
    finally:
        stop.restore()


def train(args: Args, stop: StopRequest) -> str:
    resumed = None
    if args.resume:
        ckpt_path, resumed = newest_complete_checkpoint(args.resume)
        args = resume_args(args, json.loads(resumed["args"]))
    args = resolve_args(args)

    # Environments (made before anything is written, so a broken env id writes nothing)
    random.seed(args.seed)
    np.random.seed(args.seed)
    env = make_env(args.env_id, args.seed)
    eval_envs = gym.vector.SyncVectorEnv([lambda: gym.make(args.env_id) for _ in range(args.eval_episodes)])
    if not isinstance(env.action_space, gym.spaces.Box):
        raise SystemExit(f"error: --env-id {args.env_id!r} has a discrete action space; SAC needs a continuous (Box) one")
    obs_dim = int(np.prod(env.observation_space.shape))
    action_dim = int(np.prod(env.action_space.shape))

    if resumed is None:
        run_dir = make_run_dir(args)
    else:
        run_dir = os.path.dirname(os.path.dirname(os.path.abspath(ckpt_path)))
    writer = SummaryWriter(run_dir)
    if resumed is None:
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    else:  # TensorBoard drops every event of an earlier session from this step on (torch's purge_step)
        writer.purge_from(int(resumed["step"]) + 1)
    save_atomic(os.path.join(run_dir, "args.json"), json.dumps(asdict(args), indent=2).encode())
    action_scale = (env.action_space.high - env.action_space.low) / 2.0
    action_bias = (env.action_space.high + env.action_space.low) / 2.0
    agent = make_sac(args, obs_dim, action_dim, action_scale, action_bias)
    state, masks, update, prune, used_weights_of = agent.state, agent.masks, agent.update, agent.prune, agent.used_weights_of
    topology_update, dynamic = agent.topology_update, args.prune_method in DYNAMIC_TOPOLOGY
    use_masks = bool(cp.named_kernels(masks.actor))
    print(f"run: {run_dir}  method={args.prune_method} target_sparsity={args.target_sparsity} reading={args.plad_reading} "
          f"memory_reset={args.memory_reset} dwr={args.dwr} ({args.dwr_form}{', ' + args.dwr_gain if args.dwr_form == 'weights' else ''})  "
          f"devices={jax.devices()}")

    def evaluate(acting_weights) -> float:
        """Mean return of the deterministic policy over --eval-episodes parallel episodes."""
        obs, _ = eval_envs.reset()
        returns = np.zeros(args.eval_episodes)
        running = np.ones(args.eval_episodes, bool)
        while running.any():
            actions = np.asarray(agent.act_deterministic(acting_weights, obs))
            obs, rewards, terminations, truncations, _ = eval_envs.step(actions)
            returns += rewards * running
            running &= ~(terminations | truncations)
        return float(returns.mean())

    rb = ReplayBuffer(args.buffer_size, obs_dim, action_dim, args.seed)
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    acting_weights = used_weights_of(state, masks)[0]
    wsr_reference = used_weights_of(state, masks) if args.track_wsr_freq else None
    act_key = jax.random.fold_in(jax.random.PRNGKey(args.seed), 1)
    prune_key = jax.random.fold_in(jax.random.PRNGKey(args.seed), 2)
    collect_key = jax.random.fold_in(jax.random.PRNGKey(args.seed), 4)
    diagnostics_rng = np.random.default_rng([args.seed, 5])
    obs, _ = env.reset(seed=args.seed)
    eval_envs.reset(seed=args.seed + 10_000)  # evaluation episodes: their own seed stream
    # the loop's counters; with the state, masks, buffer and envs they are all a checkpoint holds
    loop = dict(global_step=0, grad_steps=0, memory_resets=0, mask_updates=0, extra_env_steps=0, prune_due=False,
                last_return=float("nan"), last_eval=float("nan"))
    info = None  # the losses of the last update, logged at the next --log-freq step
    saved_rows, previous_files = [], []  # buffer files of the newest and of the previous checkpoint

    def checkpoint_payload() -> dict:
        return {
            "format_version": CHECKPOINT_FORMAT, "algorithm": "sac", "step": loop["global_step"],
            "args": json.dumps(asdict(args)),
            "state": serialization.to_state_dict(state._asdict()), "masks": serialization.to_state_dict(masks._asdict()),
            "acting_weights": serialization.to_state_dict(acting_weights),
            "wsr_reference": None if wsr_reference is None else serialization.to_state_dict(wsr_reference),
            "counters": {k: loop[k] for k in ("global_step", "grad_steps", "memory_resets", "mask_updates", "extra_env_steps")},
            "loop": {"prune_due": loop["prune_due"], "last_return": loop["last_return"], "last_eval": loop["last_eval"],
                     "obs": obs,
                     "pending_info": None if info is None else {k: np.asarray(v) for k, v in jax.device_get(info).items()}},
            "numpy_rng": rng_state(rb.rng), "diagnostics_rng": rng_state(diagnostics_rng),
            "env": mujoco_env_state(env),
            "eval_envs": [rng_state(e.unwrapped.np_random) for e in eval_envs.envs],
            "buffer": {"written": rb.written, "size": rb.size, "files": list(saved_rows)},
        }

    def checkpoint():
        """Write checkpoint step_{N}: the buffer rows added since the last one, then the rest
        (atomically, last). Row files no checkpoint of the last two needs are deleted."""
        nonlocal saved_rows, previous_files
        for tree in (state, acting_weights):
            if not all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(tree)):
                stop_nonfinite("a parameter", loop["global_step"])
        step = loop["global_step"]
        os.makedirs(os.path.join(ckpt_dir, "buffer"), exist_ok=True)
        first = saved_rows_end(saved_rows)
        floor = rb.written - rb.size  # the oldest live row
        new = []
        for a, b in ring_pieces(max(first, floor), rb.written, rb.capacity):
            new.append(f"rows_{a:012d}_{b:012d}.npz")
            save_atomic(os.path.join(ckpt_dir, "buffer", new[-1]), lambda f: np.savez(f, **rb.rows(a, b)))
        files = [f for f in saved_rows if rows_range(f)[1] > floor] + new
        saved_rows = files
        save_atomic(os.path.join(ckpt_dir, f"step_{step:08d}.msgpack"), serialization.msgpack_serialize(checkpoint_payload()))
        for f in os.listdir(os.path.join(ckpt_dir, "buffer")):  # keep what this and the previous checkpoint list
            if f.endswith(".npz") and f not in files and f not in previous_files:
                os.remove(os.path.join(ckpt_dir, "buffer", f))
        previous_files = files
        if args.keep_checkpoints:
            for old in sorted(glob.glob(os.path.join(ckpt_dir, "step_*.msgpack")))[:-args.keep_checkpoints]:
                os.remove(old)

    def stop_nonfinite(what: str, step: int):
        writer.close()
        print(f"error: step {step}: {what} is not finite (NaN or inf); stopping. The last good "
              f"checkpoint is kept: resume from it with --resume {run_dir}", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_NONFINITE)

    if resumed is not None:  # put everything back as it was after step N
        state = SACState(**serialization.from_state_dict(agent.state._asdict(), resumed["state"]))
        masks = PerNetwork(**serialization.from_state_dict(agent.masks._asdict(), resumed["masks"]))
        acting_weights = serialization.from_state_dict(acting_weights, resumed["acting_weights"])
        if wsr_reference is not None and resumed["wsr_reference"] is not None:
            wsr_reference = serialization.from_state_dict(wsr_reference, resumed["wsr_reference"])
        loop.update(resumed["counters"])
        loop.update({k: resumed["loop"][k] for k in ("prune_due", "last_return", "last_eval")})
        obs = np.asarray(resumed["loop"]["obs"])
        if resumed["loop"]["pending_info"] is not None:
            info = {k: jnp.asarray(v) for k, v in resumed["loop"]["pending_info"].items()}
        set_rng_state(rb.rng, resumed["numpy_rng"])
        set_rng_state(diagnostics_rng, resumed["diagnostics_rng"])
        restore_mujoco_env_state(env, resumed["env"])
        for e, saved in zip(eval_envs.envs, resumed["eval_envs"]):
            set_rng_state(e.unwrapped.np_random, saved)
        saved_rows = list(resumed["buffer"]["files"])
        for f in saved_rows:
            with np.load(os.path.join(ckpt_dir, "buffer", f)) as rows:
                rb.write_rows(dict(rows))
        rb.written, rb.size = int(resumed["buffer"]["written"]), int(resumed["buffer"]["size"])
        previous_files = list(saved_rows)
        print(f"resumed from {ckpt_path} at step {loop['global_step']} (of {args.total_timesteps})", flush=True)
    memory_resets, grad_steps, mask_updates, prune_due = (loop[k] for k in ("memory_resets", "grad_steps", "mask_updates", "prune_due"))
    extra_env_steps, last_return, last_eval = loop["extra_env_steps"], loop["last_return"], loop["last_eval"]
    start_step = loop["global_step"]
    start_time, window_time, window_step = time.time(), time.time(), start_step

    def env_step(action, policy_action, global_step: int):
        """One step of the training env into the buffer; a finished episode is logged and restarted."""
        nonlocal obs, last_return
        next_obs, reward, terminated, truncated, ep_info = env.step(action)
        rb.add(obs, action, reward, next_obs, terminated, terminated or truncated, policy_action)  # truncation bootstraps
        obs = next_obs
        if terminated or truncated:
            last_return = float(ep_info["episode"]["r"])
            writer.add_scalar("charts/episodic_return", last_return, global_step)
            writer.add_scalar("charts/episodic_length", int(ep_info["episode"]["l"]), global_step)
            obs, _ = env.reset()

    def policy_step(key, i: int):
        """The stochastic policy's action (and its mean action) at the current observation."""
        return (x[0] for x in jax.device_get(agent.act(acting_weights, obs[None], key, i)))
    for global_step in range(start_step + 1, args.total_timesteps + 1):
        # Act: uniform random actions before learning starts, the stochastic policy after
        if global_step <= args.learning_starts:
            action = policy_action = env.action_space.sample()
        else:
            action, policy_action = policy_step(act_key, global_step)
        env_step(action, policy_action, global_step)

        # --- PlaD, part 1: periodic memory reset (Section 5). Empty the buffer, then collect
        # --collection-after-reset transitions with the current policy before updating again:
        # counted steps with updates paused (Table 7), or extra uncounted steps (reference code)
        if args.memory_reset and global_step % args.memory_reset_interval == 0 and global_step < args.total_timesteps:
            rb.clear()
            memory_resets += 1
            writer.add_scalar("charts/memory_resets", memory_resets, global_step)
            if not args.collection_counts_steps:
                for _ in range(args.collection_after_reset):
                    extra_env_steps += 1
                    env_step(*policy_step(collect_key, extra_env_steps), global_step)
                writer.add_scalar("charts/extra_env_steps", extra_env_steps, global_step)

        # One gradient step per env step once enough data is in the buffer
        min_buffer = args.collection_after_reset if memory_resets else args.learning_starts
        learning = global_step > args.learning_starts and rb.size >= max(min_buffer, 1)
        if learning and dynamic and global_step % args.mask_update_freq == 0 and global_step <= args.mask_update_end:
            # Baselines SET / RigL / RLx2: a topology update takes the place of this step's gradient step
            drop_fraction = cp.cosine_drop_fraction(global_step, args.drop_fraction, args.mask_update_end)
            state, masks, acting_weights = topology_update(state, masks, rb.sample(args.batch_size), jnp.float32(drop_fraction),
                                                          jax.random.fold_in(prune_key, global_step))
            mask_updates += 1
        elif learning:
            nstep = args.nstep if grad_steps >= args.nstep_delay else 1  # RLx2's delayed multi-step target
            state, acting_weights, info = update(state, masks, rb.sample(args.batch_size, nstep))
            grad_steps += 1

        # Baseline RLx2's dynamic buffer: forget the oldest data while it is far from the current policy
        if args.dynamic_buffer and global_step % args.buffer_adjust_interval == 0 and rb.size:
            distance = adjust_dynamic_buffer(rb, lambda o: np.asarray(agent.act_deterministic(acting_weights, o)),
                                             action_scale, args)
            writer.add_scalar("charts/rlx2_buffer_distance", distance, global_step)

        # --- PlaD, part 2 (and Magnitude, Random): iterative pruning on the polynomial schedule,
        # counted in env steps (--schedule-clock env) or gradient steps (grad). One due where no
        # gradient step happens (before learning starts, while the buffer refills after a reset)
        # waits for the next gradient step, so pruned networks always train on (as in Jaxpruner,
        # whose schedule counts optimizer steps); it then prunes to the schedule's current sparsity.
        # With --schedule-clock grad the schedule counts gradient steps: it moves only when one happened.
        schedule_step = grad_steps if args.schedule_clock == "grad" else global_step
        if args.prune_method in DENSE_TO_SPARSE and (args.schedule_clock == "env" or learning):
            prune_due |= cp.is_prune_step(schedule_step, args.prune_start, args.prune_end, args.prune_freq)
        if prune_due and learning:
            counts = PerNetwork(*(cp.target_counts(d, m, schedule_step, args.prune_start, args.prune_end)
                             for d, m in zip(agent.target_density, masks)))
            state, masks = prune(state, masks, counts, jax.random.fold_in(prune_key, global_step))
            acting_weights = used_weights_of(state, masks)[0]
            mask_updates += 1
            prune_due = False

        # Logging
        if global_step % args.log_freq == 0:
            now = time.time()
            sps = (global_step - window_step) / (now - window_time)
            window_time, window_step = now, global_step
            writer.add_scalar("charts/SPS", sps, global_step)
            writer.add_scalar("charts/buffer_size", rb.size, global_step)
            writer.add_scalar("charts/mask_updates", mask_updates, global_step)
            if info is not None:  # losses of the last update, if one happened since the last log
                if rb.size:  # (not right after a memory reset)
                    info.update(agent.diagnostics(state, masks, rb.sample(args.batch_size, rng=diagnostics_rng)))
                for tag, value in jax.device_get(info).items():
                    if not np.isfinite(value):
                        stop_nonfinite(tag, global_step)
                    writer.add_scalar(tag, value, global_step)
                info = None
            if use_masks:
                writer.add_scalar("sparsity/actor", cp.sparsity_report(masks.actor)["total"], global_step)
                writer.add_scalar("sparsity/critic", cp.sparsity_report(masks.critic)["total"], global_step)
        if args.track_wsr_freq and global_step % args.track_wsr_freq == 0:
            current = used_weights_of(state, masks)
            for net, new, old in zip(("actor", "critic"), current, wsr_reference):
                layers = cp.layer_wsr(new, old)
                wsr = cp.model_wsr(layers, members=WSR_MEMBERS[net])
                writer.add_scalar(f"plasticity/wsr_{net}", wsr, global_step)
                for name, value in layers.items():
                    writer.add_scalar(f"plasticity/wsr_{net}/{name}", value, global_step)
            wsr_reference = current
            if rb.size:  # App. B.2: how far the oldest data in the buffer is from the current policy
                oldest_obs, oldest_actions, _ = rb.oldest(POLICY_DISTANCE_K)
                distance = policy_distance(np.asarray(agent.act_deterministic(acting_weights, oldest_obs)), oldest_actions)
                writer.add_scalar("plasticity/policy_distance", distance, global_step)
        if args.eval_freq and global_step % args.eval_freq == 0:
            t0 = time.time()
            last_eval = evaluate(acting_weights)
            writer.add_scalar("eval/episodic_return", last_eval, global_step)
            window_time += time.time() - t0  # keep evaluation out of the training SPS
        if (args.checkpoint_freq and global_step % args.checkpoint_freq == 0) or stop.signum is not None:
            loop.update(global_step=global_step, grad_steps=grad_steps, memory_resets=memory_resets,
                        mask_updates=mask_updates, extra_env_steps=extra_env_steps, prune_due=prune_due,
                        last_return=last_return, last_eval=last_eval)
            try:
                checkpoint()
            except OSError as e:
                raise SystemExit(f"error: step {global_step}: checkpoint not written to {ckpt_dir} ({e.strerror}); "
                                 "the previous checkpoint is intact")
        if stop.signum is not None:
            writer.close()
            print(f"stopped by {signal.Signals(stop.signum).name} after step {global_step}; checkpoint written. "
                  f"Continue with: python {os.path.basename(__file__)} --resume {run_dir}", flush=True)
            raise SystemExit(EXIT_STOPPED)
        if global_step % args.progress_freq == 0:
            sparsity = cp.sparsity_report(masks.actor)["total"] if use_masks else 0.0
            elapsed = time.time() - start_time
            eta = elapsed / (global_step - start_step) * (args.total_timesteps - global_step)
            print(f"step {global_step:>8d}/{args.total_timesteps}  SPS {(global_step - start_step) / elapsed:6.1f}  "
                  f"elapsed {format_duration(elapsed)}  ETA {format_duration(eta)}  "
                  f"return {last_return:8.1f}  eval {last_eval:8.1f}  sparsity(actor) {sparsity:.3f}  "
                  f"buffer {rb.size}  resets {memory_resets}", flush=True)

    if args.save_model:
        # The networks as they compute: masked weights exactly 0, DWR applied; load with
        # flax.serialization.from_bytes and run with a plain Actor(...).apply.
        actor_used, critic_used = used_weights_of(state, masks)
        model_path = os.path.join(run_dir, f"{args.exp_name}.cleanrl_model")
        save_atomic(model_path, serialization.to_bytes({"actor": actor_used, "critic": critic_used}))
        print(f"model saved to {model_path}")
    # The run reached --total-timesteps: sweep.py skips it and report.py counts it as finished
    save_atomic(os.path.join(run_dir, "done.json"), json.dumps({"total_timesteps": args.total_timesteps}).encode())
    env.close()
    eval_envs.close()
    writer.close()
    return run_dir


if __name__ == "__main__":
    main(tyro.cli(Args))
