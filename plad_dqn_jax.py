# PlaD's implicit-sparsity study: DQN on Atari, one file, CleanRL style.
"""DQN on Atari with the plasticity metrics of Section 4 and the pruning of PlaD.

Section 4 and Appendix A of the paper train dense DQN agents and watch their weights: the
Weight Shrinkage Ratio (Eq. 2) rises, the gradient shrinkage ratio settles near 50%, weights
that shrink keep shrinking (overlap coefficient), and the feasible pruning ratio grows. This
script logs those metrics online, writes checkpoints for `wsr_probe.py`, and prunes with the
same rules as `plad_sac_jax.py` (`--prune-method {dense,plad,magnitude,random}`).

    python plad_dqn_jax.py --env-id BreakoutNoFrameskip-v4 --prune-method dense --track-wsr-freq 200000
"""

import dataclasses
import functools
import glob
import json
import os
import pickle
import random
import signal
import sys
import time
from dataclasses import asdict, dataclass
from typing import Literal, NamedTuple, Optional

import ale_py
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

gym.register_envs(ale_py)
CHECKPOINT_FORMAT = 2  # 2: replay memory, env state and loop state, for an exact resume


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run name)"""
    seed: int = 1
    """seed of the experiment (env, network, buffer sampling, random masks)"""
    env_id: str = "BreakoutNoFrameskip-v4"
    """an ale-py Atari id without frame skip (BreakoutNoFrameskip-v4, PongNoFrameskip-v4, SeaquestNoFrameskip-v4, ...)"""
    total_timesteps: int = 1_000_000
    """total environment steps (each is 4 emulator frames)"""

    # DQN (Table 6 of the paper)
    learning_rate: float = 1e-4
    """Adam learning rate"""
    buffer_size: int = 1_000_000
    """replay memory capacity (frames; about as many transitions)"""
    gamma: float = 0.99
    """discount factor"""
    target_network_frequency: int = 1000
    """env steps between copies of the Q-network into the target network"""
    batch_size: int = 32
    """minibatch size"""
    start_e: float = 1.0
    """initial exploration epsilon"""
    end_e: float = 0.01
    """final exploration epsilon"""
    exploration_fraction: float = 0.1
    """fraction of --total-timesteps over which epsilon decays linearly"""
    exploration_steps: Optional[int] = None
    """env steps of the epsilon decay; None = --exploration-fraction x --total-timesteps (fixed at the start)"""
    learning_starts: int = 80_000
    """env steps before learning starts"""
    train_frequency: int = 4
    """env steps between gradient steps"""
    activation: Literal["relu", "leaky_relu", "sigmoid"] = "relu"
    """hidden activation of the Q-network (App. A's activation ablation)"""

    # Pruning (same names and meanings as plad_sac_jax.py)
    prune_method: Literal["dense", "plad", "magnitude", "random"] = "dense"
    """dense: no pruning; plad: magnitude pruning + memory reset + DWR; magnitude / random: iterative pruning alone"""
    target_sparsity: Optional[float] = None
    """final fraction of kernel weights pruned; None = 0.9 (0 for dense)"""
    sparsity_distribution: Literal["erk", "uniform"] = "erk"
    """how the target sparsity is spread over the conv and dense kernels"""
    prune_start: Optional[int] = None
    """env step at which pruning starts; None = 20% of --total-timesteps"""
    prune_end: Optional[int] = None
    """env step at which the target sparsity is reached; None = 80% of --total-timesteps"""
    prune_freq: int = 1000
    """env steps between mask updates of the polynomial schedule"""
    memory_reset: tyro.conf.DisallowNone[Optional[bool]] = None
    """periodic memory reset: empty the replay memory every --memory-reset-interval steps; unset = on for plad only"""
    memory_reset_interval: int = 200_000
    """env steps between memory resets"""
    collection_after_reset: int = 50_000
    """new transitions collected after a reset before gradient steps resume"""
    dwr: tyro.conf.DisallowNone[Optional[bool]] = None
    """dynamic weight rescaling (Eq. 4) of the hidden kernels in every forward pass; unset = on for plad only"""
    dwr_gain: Literal["fan-in", "none"] = "fan-in"
    """fan-in: scale DWR's unit-variance weights by 1/sqrt(density*fan_in); none: Eq. 4 as printed"""
    dwr_eps: float = 1e-5
    """epsilon of Eq. 4"""
    dwr_heads: bool = False
    """also rescale the output layer (Q head); by default it is only masked"""

    # Logging, metrics, saving
    log_freq: int = 1000
    """env steps between TensorBoard loss/SPS scalars"""
    progress_freq: int = 10_000
    """env steps between progress lines on the console"""
    track_wsr_freq: int = 200_000
    """k of Eq. 2: env steps between plasticity measurements (WSR, gradient shrinkage, overlap; 0: off)"""
    probe_batch_size: int = 256
    """transitions in the fixed probe batch whose TD-loss gradient gives the gradient shrinkage ratio"""
    checkpoint_freq: int = 0
    """env steps between checkpoints in runs/{run_name}/checkpoints/ (0: off)"""
    save_model: bool = False
    """save the final Q-network, masked and rescaled, to runs/{run_name}/{exp_name}.cleanrl_model"""
    keep_checkpoints: int = 0
    """parameter checkpoints kept on disk, newest first (0: all, as wsr_probe.py needs); the memory is kept once"""
    runs_dir: str = "runs"
    """folder under which runs/{run_name} is created"""
    run_name: Optional[str] = None
    """the run's folder name; None = {env_id}__{exp_name}__{method}{sparsity}__{seed}__{unix time}. An existing
    folder is refused unless --resume"""
    resume: Optional[str] = None
    """continue a run from its newest complete checkpoint (a run folder) or from one checkpoint file; its
    arguments come from the checkpoint: only --total-timesteps and logging/output flags may be given"""


def resolve_args(args: Args) -> Args:
    """Fill method-dependent defaults and reject bad input with one line naming the flag."""

    def fail(msg: str):
        raise SystemExit(f"error: {msg}")

    args = dataclasses.replace(args)
    try:
        spec = gym.spec(args.env_id)
    except gym.error.Error:
        fail(f"--env-id {args.env_id!r} is not a registered gymnasium env (e.g. BreakoutNoFrameskip-v4, PongNoFrameskip-v4)")
    if "ale_py" not in str(spec.entry_point) or spec.kwargs.get("frameskip", 1) != 1:
        fail(f"--env-id {args.env_id!r} is not an ale-py Atari id without frame skip; allowed: *NoFrameskip-v4 ids "
             "such as BreakoutNoFrameskip-v4")
    for name in ("total_timesteps", "buffer_size", "batch_size", "prune_freq", "memory_reset_interval", "train_frequency",
                 "target_network_frequency", "log_freq", "progress_freq", "probe_batch_size"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(args, name)}")
    for name in ("learning_starts", "collection_after_reset", "track_wsr_freq", "checkpoint_freq"):
        if getattr(args, name) < 0:
            fail(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not 0.0 < args.exploration_fraction <= 1.0:
        fail(f"--exploration-fraction must be in (0, 1], got {args.exploration_fraction}")
    if args.exploration_steps is None:
        args.exploration_steps = max(1, int(args.exploration_fraction * args.total_timesteps))
    if args.exploration_steps <= 0:
        fail(f"--exploration-steps must be a positive integer, got {args.exploration_steps}")
    if args.keep_checkpoints < 0:
        fail(f"--keep-checkpoints must be >= 0, got {args.keep_checkpoints}")
    try:
        args.target_sparsity, args.prune_start, args.prune_end = cp.resolve_schedule(
            args.prune_method, args.target_sparsity, args.total_timesteps, args.prune_start, args.prune_end)
    except ValueError as e:
        fail(str(e))
    args.memory_reset = args.prune_method == "plad" if args.memory_reset is None else args.memory_reset
    args.dwr = args.prune_method == "plad" if args.dwr is None else args.dwr
    if args.memory_reset and args.memory_reset_interval <= args.collection_after_reset:
        fail(f"--memory-reset-interval ({args.memory_reset_interval}) must be larger than --collection-after-reset "
             f"({args.collection_after_reset})")
    if args.batch_size > args.buffer_size:
        fail(f"--batch-size ({args.batch_size}) must not exceed --buffer-size ({args.buffer_size})")
    if not (0.0 <= args.end_e <= args.start_e <= 1.0):
        fail(f"--start-e and --end-e need 0 <= end <= start <= 1, got {args.start_e} and {args.end_e}")
    if not 0.0 <= args.gamma <= 1.0:
        fail(f"--gamma must be in [0, 1], got {args.gamma}")
    positive = {"learning-rate": args.learning_rate, "dwr-eps": args.dwr_eps}
    periodic = {"checkpoint-freq": args.checkpoint_freq, "track-wsr-freq": args.track_wsr_freq}
    try:
        for warning in cp.check_run_flags(args.total_timesteps, args.learning_starts, args.buffer_size, args.memory_reset,
                                          args.collection_after_reset, positive, periodic):
            print(warning)
    except ValueError as e:
        fail(str(e))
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

    def close(self):
        self._writer.close()


# --- Atari preprocessing ----------------------------------------------------------------
class EpisodicLife(gym.Wrapper):
    """A lost life ends the episode for learning; the game itself resets only when it is over
    (gymnasium's terminal_on_life_loss resets the whole game instead)."""

    def __init__(self, env):
        super().__init__(env)
        self.lives, self.game_over = 0, True

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.game_over = terminated or truncated
        lives = self.env.unwrapped.ale.lives()
        if 0 < lives < self.lives:
            terminated = True
        self.lives = lives
        return obs, reward, terminated, truncated, info

    def reset(self, **kwargs):
        if self.game_over:
            obs, info = self.env.reset(**kwargs)
        else:  # a no-op step from the state where the life was lost
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:
                obs, info = self.env.reset(**kwargs)
        self.lives = self.env.unwrapped.ale.lives()
        return obs, info


class FireReset(gym.Wrapper):
    """Press FIRE after a reset, for games that wait for it (Breakout, ...)."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        for action in (1, 2):
            obs, _, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                obs, info = self.env.reset(**kwargs)
        return obs, info


def make_env(env_id: str, seed: int) -> gym.Env:
    """Standard DQN preprocessing: gymnasium's own wrappers (no-op reset, frame skip 4 with a max
    over the last two frames, 84x84 grayscale, reward sign, 4-frame stack) plus the two it has
    no wrapper for (episodic life, fire on reset)."""
    env = gym.make(env_id)
    env = gym.wrappers.RecordEpisodeStatistics(env)  # returns of whole games, unclipped
    env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84, grayscale_obs=True)
    env = EpisodicLife(env)
    if "FIRE" in env.unwrapped.get_action_meanings():
        env = FireReset(env)
    env = gym.wrappers.TransformReward(env, lambda r: float(np.sign(r)))
    env = gym.wrappers.FrameStackObservation(env, 4)
    env.action_space.seed(seed)
    return env


# --- Q-network (the Nature CNN, as CleanRL's DQN uses it) ------------------------------
ACTIVATIONS = {"relu": nn.relu, "leaky_relu": nn.leaky_relu, "sigmoid": nn.sigmoid}
Q_HEAD = ("q_head",)  # output layer, left out of DWR unless --dwr-heads


class QNetwork(nn.Module):
    action_dim: int
    activation: str

    @nn.compact
    def __call__(self, x):  # x: (batch, 4, 84, 84) uint8
        act = ACTIVATIONS[self.activation]
        x = jnp.transpose(x, (0, 2, 3, 1)) / 255.0
        x = act(nn.Conv(32, (8, 8), (4, 4), padding="VALID", name="conv1")(x))
        x = act(nn.Conv(64, (4, 4), (2, 2), padding="VALID", name="conv2")(x))
        x = act(nn.Conv(64, (3, 3), (1, 1), padding="VALID", name="conv3")(x))
        x = x.reshape((x.shape[0], -1))
        x = act(nn.Dense(512, name="fc1")(x))
        return nn.Dense(self.action_dim, name="q_head")(x)


# --- Replay memory: each 84x84 frame stored once, stacks rebuilt at sampling -------------
class Batch(NamedTuple):
    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminations: np.ndarray


class FrameReplayMemory:
    """A ring of slots, one frame each: every env step writes the newest frame of its next
    observation (and the transition: action, reward, termination); every reset writes the
    first frame of the episode (and no transition). The 4-frame stacks of a transition in slot
    j are the frames of slots j-4..j-1 (obs) and j-3..j (next obs); slots before the episode's
    first are replaced by its first frame, as gymnasium's FrameStackObservation pads. Slots
    are addressed by an ever-growing counter; slot s lives in row s % capacity."""

    STACK = 4

    def __init__(self, capacity: int, frame_shape=(84, 84), seed: int = 0):
        self.capacity = capacity
        self.frames = np.zeros((capacity, *frame_shape), np.uint8)
        self.actions = np.zeros(capacity, np.uint8)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminations = np.zeros(capacity, np.bool_)
        self.has_transition = np.zeros(capacity, np.bool_)
        self.episode_start = np.zeros(capacity, np.int64)  # counter of the episode's first slot
        self.rng = np.random.default_rng(seed)
        self.next_slot, self.oldest, self.current_start = 0, 0, 0

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.frames, self.actions, self.rewards, self.terminations,
                                       self.has_transition, self.episode_start))

    @property
    def size(self) -> int:
        """Transitions that can be sampled (approximately: slots in the memory)."""
        return self.next_slot - self.oldest

    def _write(self, frame, action, reward, terminated, has_transition):
        row = self.next_slot % self.capacity
        self.frames[row], self.actions[row], self.rewards[row] = frame, action, reward
        self.terminations[row], self.has_transition[row], self.episode_start[row] = terminated, has_transition, self.current_start
        self.next_slot += 1
        self.oldest = max(self.oldest, self.next_slot - self.capacity)

    def start_episode(self, first_obs: np.ndarray):
        """After env.reset(): the stack is the first frame repeated."""
        self.current_start = self.next_slot
        self._write(first_obs[-1], 0, 0.0, False, False)

    def add(self, action: int, reward: float, next_obs: np.ndarray, terminated: bool):
        self._write(next_obs[-1], action, reward, terminated, True)

    def clear(self):
        """Memory reset (Section 5): nothing before now can be sampled; the arrays are reused."""
        self.oldest = self.next_slot

    def _stacks(self, slots: np.ndarray):
        """(obs, next_obs) stacks of the transitions in `slots` (counters), each (n, 4, 84, 84)."""
        start = self.episode_start[slots % self.capacity]
        offsets = np.arange(-self.STACK, 1)  # j-4 .. j
        needed = np.maximum(slots[:, None] + offsets, start[:, None])
        frames = self.frames[needed % self.capacity]
        return frames[:, :-1], frames[:, 1:]

    def valid(self, slots: np.ndarray) -> np.ndarray:
        """Slots holding a transition whose every frame is still in the memory."""
        rows = slots % self.capacity
        first_frame = np.maximum(slots - self.STACK, self.episode_start[rows])
        return self.has_transition[rows] & (first_frame >= self.oldest) & (slots >= self.oldest)

    def sample(self, batch_size: int) -> Batch:
        slots = np.empty(0, np.int64)
        while len(slots) < batch_size:
            draw = self.rng.integers(self.oldest, self.next_slot, 2 * batch_size)
            slots = np.concatenate([slots, draw[self.valid(draw)]])
        slots = slots[:batch_size]
        rows = slots % self.capacity
        obs, next_obs = self._stacks(slots)
        return Batch(obs, self.actions[rows].astype(np.int32), self.rewards[rows], next_obs,
                     self.terminations[rows].astype(np.float32))

    FIELDS = ("frames", "actions", "rewards", "terminations", "has_transition", "episode_start")

    def rows(self, first: int, last: int) -> dict:
        """Slots first..last-1, for a checkpoint: views of the arrays, so [first, last) must not
        wrap around the ring (see ring_pieces)."""
        start = first % self.capacity
        assert last - first <= self.capacity - start, "a range that wraps around the ring"
        return {"first": np.int64(first), "last": np.int64(last),
                **{k: getattr(self, k)[start:start + last - first] for k in self.FIELDS}}

    def write_rows(self, saved: dict):
        rows = np.arange(int(saved["first"]), int(saved["last"])) % self.capacity
        for k in self.FIELDS:
            getattr(self, k)[rows] = saved[k]

    def can_sample(self, n: int = 1) -> bool:
        slots = np.arange(self.oldest, self.next_slot)
        return int(self.valid(slots[-4 * n:]).sum()) >= n if len(slots) else False


class DQNState(NamedTuple):
    q_params: dict  # raw weights: what Adam updates and magnitude pruning scores
    target_params: dict
    opt_state: optax.OptState


def used_weights(raw: dict, masks: dict, args: Args) -> dict:
    """The weights the Q-network computes with (masks, and DWR with --dwr; the head only masked by default).
    The raw weights are 0 where the masks are (re-masked after every step and prune; the target is
    a copy), so the masking itself is not repeated here."""
    return cp.used_weights(raw, masks, args.dwr, args.dwr_eps, args.dwr_gain, () if args.dwr_heads else Q_HEAD,
                           masked=True)


def format_duration(seconds: float) -> str:
    """'1h02m03s' (or '2m03s') for the progress line."""
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"


def linear_schedule(start_e: float, end_e: float, duration: int, t: int) -> float:
    return max(end_e, start_e + (end_e - start_e) * t / duration)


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


# --- Checkpoints and exact resume (the same scheme as plad_sac_jax.py) -------------------
RESUMABLE_FLAGS = ("total_timesteps", "log_freq", "progress_freq", "track_wsr_freq", "checkpoint_freq",
                   "keep_checkpoints", "save_model", "runs_dir", "run_name", "resume")
EXIT_STOPPED, EXIT_NONFINITE = 75, 3  # stopped by a signal after a checkpoint; a non-finite loss or parameter
ENV_STATE = {  # wrapper -> the attributes its next steps depend on
    gym.wrappers.RecordEpisodeStatistics: ("episode_returns", "episode_lengths"),
    gym.wrappers.AtariPreprocessing: ("obs_buffer", "lives", "game_over"),
    "EpisodicLife": ("lives", "game_over"),
    gym.wrappers.FrameStackObservation: ("obs_queue",),
}


def _env_chain(env):
    while True:
        yield env
        if not hasattr(env, "env"):
            return
        env = env.env


def _state_attrs(wrapper) -> tuple:
    for kind, attrs in ENV_STATE.items():
        if (isinstance(kind, str) and type(wrapper).__name__ == kind) or (not isinstance(kind, str) and isinstance(wrapper, kind)):
            return attrs
    return ()


def host_state(env) -> bytes:
    """The training env (ALE's state with its RNG, the env's and its action space's RNGs, each
    wrapper's episode state: frame stack, max-pool buffer, lives) and Python's `random` (epsilon-
    greedy), pickled: written and read only by this script."""
    u = env.unwrapped
    wrappers = [{a: getattr(w, a) for a in _state_attrs(w)} for w in _env_chain(env)]
    return pickle.dumps({"ale": u.ale.cloneState(include_rng=True), "np_random": u.np_random.bit_generator.state,
                         "action_space": u.action_space.np_random.bit_generator.state, "wrappers": wrappers,
                         "random": random.getstate()})


def restore_host_state(env, blob: bytes):
    saved = pickle.loads(blob)
    u = env.unwrapped
    u.ale.restoreState(saved["ale"])
    u.np_random.bit_generator.state = saved["np_random"]
    u.action_space.np_random.bit_generator.state = saved["action_space"]
    for w, attrs in zip(_env_chain(env), saved["wrappers"]):
        for a, v in attrs.items():
            setattr(w, a, v)
    random.setstate(saved["random"])


class StopRequest:
    """SIGTERM, SIGINT, SIGUSR1, SIGUSR2: stop after the current step with a checkpoint; a second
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


def rows_range(name: str) -> tuple:
    first, last = name[len("rows_"):-len(".npz")].split("_")
    return int(first), int(last)


def load_checkpoint_file(path: str) -> dict:
    try:
        with open(path, "rb") as f:
            ckpt = serialization.msgpack_restore(f.read())
    except Exception as e:  # noqa: BLE001 - a truncated or corrupt file: the same one-line answer
        raise ValueError(f"checkpoint {path} cannot be read ({type(e).__name__}: truncated or corrupt)")
    if ckpt.get("algorithm") != "dqn" or ckpt.get("format_version") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path} is format {ckpt.get('format_version')!r} of {ckpt.get('algorithm')!r}; "
                         f"--resume reads format {CHECKPOINT_FORMAT} of 'dqn'")
    missing = [f for f in ckpt["memory"]["files"] if not os.path.exists(os.path.join(os.path.dirname(path), "memory", f))]
    if missing:
        raise ValueError(f"checkpoint {path} misses its memory file(s) {', '.join(missing)}")
    return ckpt


def newest_complete_checkpoint(resume: str):
    if os.path.isfile(resume):
        try:
            return resume, load_checkpoint_file(resume)
        except ValueError as e:
            raise SystemExit(f"error: --resume: {e}")
    for path in sorted(glob.glob(os.path.join(resume, "checkpoints", "step_*.msgpack")), reverse=True):
        try:
            return path, load_checkpoint_file(path)
        except ValueError as e:
            if "cannot be read" not in str(e) and "misses" not in str(e):
                raise SystemExit(f"error: --resume: {e}")
            print(f"warning: skipping {e}; trying the previous checkpoint", flush=True)
    raise SystemExit(f"error: --resume {resume!r}: no complete checkpoint (a run folder with checkpoints/step_*.msgpack "
                     "written with --checkpoint-freq, or one checkpoint file)")


def resume_args(given: Args, stored: dict) -> Args:
    """The run's own arguments from its checkpoint; only RESUMABLE_FLAGS may differ."""
    defaults = asdict(Args())
    unknown = set(stored) - set(defaults)
    if unknown:
        raise SystemExit(f"error: --resume: the checkpoint was written by a version with other flags ({', '.join(sorted(unknown))})")
    merged = dict(stored)
    for name, value in asdict(given).items():
        if value == defaults[name] or value == stored.get(name, defaults[name]):
            continue
        if name not in RESUMABLE_FLAGS:
            raise SystemExit(f"error: --resume: --{name.replace('_', '-')} {value} differs from the run's "
                             f"{stored.get(name)!r}; only --total-timesteps and logging/output flags may change")
        merged[name] = value
    merged["resume"] = given.resume
    return Args(**merged)


def make_run_dir(args: Args, sparse: bool) -> str:
    """--run-name exactly (refused if it exists), or {env}__{exp}__{method}{sparsity}__{seed}__{time}
    with -2, -3, ... appended while that exists (mkdir is atomic: parallel launches never clash)."""
    method = args.prune_method if not sparse else f"{args.prune_method}{args.target_sparsity:g}"
    base = os.path.join(args.runs_dir, args.run_name or f"{args.env_id}__{args.exp_name}__{method}__{args.seed}__{int(time.time())}")
    try:
        os.makedirs(args.runs_dir, exist_ok=True)
        for i in range(1, 10_000):
            try:
                os.mkdir(base if i == 1 else f"{base}-{i}")
                return base if i == 1 else f"{base}-{i}"
            except FileExistsError:
                if args.run_name:
                    raise SystemExit(f"error: --run-name {args.run_name!r}: {base} exists; continue it with --resume {base}")
    except OSError as e:
        raise SystemExit(f"error: --runs-dir {args.runs_dir!r} is not a writable folder ({e.strerror})")
    raise SystemExit(f"error: --runs-dir {args.runs_dir!r}: no free run folder name for {base}")


def main(args: Args) -> str:
    """Train one run (or continue one with --resume); returns its folder."""
    stop = StopRequest()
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
    sparse = args.prune_method != "dense"
    random.seed(args.seed)
    np.random.seed(args.seed)
    env = make_env(args.env_id, args.seed)
    n_actions = int(env.action_space.n)

    run_dir = make_run_dir(args, sparse) if resumed is None else os.path.dirname(os.path.dirname(os.path.abspath(ckpt_path)))
    writer = SummaryWriter(run_dir)
    if resumed is None:
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    else:  # TensorBoard drops every event of an earlier session from this step on
        writer.purge_from(int(resumed["step"]) + 1)
    save_atomic(os.path.join(run_dir, "args.json"), json.dumps(asdict(args), indent=2).encode())

    # Q-network, target, optimizer, masks
    key = jax.random.PRNGKey(args.seed)
    key, q_key, prune_key = jax.random.split(key, 3)
    q_network = QNetwork(n_actions, args.activation)
    obs, _ = env.reset(seed=args.seed)
    q_params = q_network.init(q_key, obs[None])
    tx = optax.adam(args.learning_rate)
    state = DQNState(q_params, q_params, tx.init(q_params))
    masks = cp.init_masks(q_params) if sparse or args.dwr else jax.tree_util.tree_map(lambda _: None, q_params)
    target_density = cp.SPARSITY_DISTRIBUTIONS[args.sparsity_distribution](q_params, args.target_sparsity)
    used = functools.partial(used_weights, args=args)

    def td_loss(used: dict, target_used: dict, batch: Batch):
        next_q = q_network.apply(target_used, batch.next_obs).max(-1)
        td_target = batch.rewards + (1.0 - batch.terminations) * args.gamma * next_q
        q = jnp.take_along_axis(q_network.apply(used, batch.obs), batch.actions[:, None], axis=-1)[:, 0]
        return jnp.mean(jnp.square(q - td_target)), q.mean()

    @jax.jit
    def update(state: DQNState, masks: dict, batch: Batch):
        target_used = used(state.target_params, masks)
        (loss, q_mean), grads = jax.value_and_grad(
            lambda raw: td_loss(used(raw, masks), target_used, batch), has_aux=True)(state.q_params)
        updates, opt_state = tx.update(grads, state.opt_state)
        q_params = cp.apply_masks(optax.apply_updates(state.q_params, updates), masks)  # pruned stay exactly 0
        return state._replace(q_params=q_params, opt_state=opt_state), used(q_params, masks), loss, q_mean

    @jax.jit
    def probe_gradient(state: DQNState, masks: dict, batch: Batch):
        """The TD-loss gradient on the fixed probe batch, w.r.t. the weights as the network uses them."""
        online_used, target_used = used(state.q_params, masks), used(state.target_params, masks)
        return jax.grad(lambda p: td_loss(p, target_used, batch)[0])(online_used)

    @jax.jit
    def greedy(acting_weights, obs):
        return jnp.argmax(q_network.apply(acting_weights, obs), axis=-1)

    @jax.jit
    def prune(state: DQNState, masks: dict, counts: dict, key: jax.Array):
        if args.prune_method == "random":
            new_masks = cp.random_prune(key, masks, counts)
        else:  # plad, magnitude: score the raw weights' magnitudes
            new_masks = cp.magnitude_prune(state.q_params, masks, counts)
        return DQNState(cp.apply_masks(state.q_params, new_masks), cp.apply_masks(state.target_params, new_masks),
                        state.opt_state), new_masks

    rb = FrameReplayMemory(args.buffer_size, seed=args.seed)
    rb.start_episode(obs)
    print(f"run: {run_dir}  method={args.prune_method} target_sparsity={args.target_sparsity} memory_reset={args.memory_reset} "
          f"dwr={args.dwr}  replay memory {rb.nbytes / 1e9:.2f} GB ({rb.nbytes / args.buffer_size:.0f} bytes per transition)  "
          f"devices={jax.devices()}", flush=True)
    if resumed is None:
        writer.add_scalar("charts/replay_bytes_per_transition", rb.nbytes / args.buffer_size, 0)
    ckpt_dir = os.path.join(run_dir, "checkpoints")

    acting_weights = used(state.q_params, masks)
    probe_batch, wsr_reference = None, None  # fixed probe batch; (weights, gradient, shrinking set) of the last measurement
    memory_resets, grad_steps, mask_updates, prune_due = 0, 0, 0, False
    last_return, loss, q_mean = float("nan"), None, None
    saved_rows, previous_files, start_step = [], [], 0  # memory files of the newest and the previous checkpoint

    def checkpoint(global_step: int):
        """The memory's slots added since the last checkpoint, then everything else (atomically, last)."""
        nonlocal saved_rows, previous_files
        if not all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(state)):
            stop_nonfinite(global_step, "a parameter")
        os.makedirs(os.path.join(ckpt_dir, "memory"), exist_ok=True)
        floor = max(rb.oldest, rb.next_slot - rb.capacity)
        first = max(floor, max((rows_range(f)[1] for f in saved_rows), default=0))
        new = []
        for a, b in ring_pieces(first, rb.next_slot, rb.capacity):
            new.append(f"rows_{a:012d}_{b:012d}.npz")
            save_atomic(os.path.join(ckpt_dir, "memory", new[-1]), lambda f: np.savez(f, **rb.rows(a, b)))
        files = [f for f in saved_rows if rows_range(f)[1] > floor] + new
        payload = {
            "format_version": CHECKPOINT_FORMAT, "algorithm": "dqn", "step": global_step, "args": json.dumps(asdict(args)),
            "state": serialization.to_state_dict(state._asdict()), "masks": {"q_network": serialization.to_state_dict(masks)},
            "acting_weights": serialization.to_state_dict(acting_weights),
            "counters": {"global_step": global_step, "grad_steps": grad_steps, "memory_resets": memory_resets,
                         "mask_updates": mask_updates},
            "loop": {"prune_due": prune_due, "last_return": last_return, "obs": np.asarray(obs),
                     "pending": None if loss is None else {"loss": np.asarray(loss), "q_mean": np.asarray(q_mean)},
                     "probe_batch": None if probe_batch is None else probe_batch._asdict(),
                     "wsr_reference": None if wsr_reference is None else serialization.to_state_dict(
                         {"weights": wsr_reference[0], "grads": wsr_reference[1], "shrinking": wsr_reference[2]})},
            "numpy_rng": json.dumps(rb.rng.bit_generator.state),
            "host_state": host_state(env),
            "memory": {"next_slot": rb.next_slot, "oldest": rb.oldest, "current_start": rb.current_start, "files": files},
            "probe_gradients": None if wsr_reference is None else serialization.to_state_dict(wsr_reference[1]),
        }
        save_atomic(os.path.join(ckpt_dir, f"step_{global_step:08d}.msgpack"), serialization.msgpack_serialize(payload))
        for f in os.listdir(os.path.join(ckpt_dir, "memory")):
            if f.endswith(".npz") and f not in files and f not in previous_files:
                os.remove(os.path.join(ckpt_dir, "memory", f))
        saved_rows, previous_files = files, files
        if args.keep_checkpoints:
            for old in sorted(glob.glob(os.path.join(ckpt_dir, "step_*.msgpack")))[:-args.keep_checkpoints]:
                os.remove(old)

    def stop_nonfinite(global_step: int, what: str):
        writer.close()
        print(f"error: step {global_step}: {what} is not finite (NaN or inf); stopping. The last good checkpoint is "
              f"kept: resume from it with --resume {run_dir}", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_NONFINITE)

    if resumed is not None:  # put everything back as it was after step N
        state = DQNState(**serialization.from_state_dict(state._asdict(), resumed["state"]))
        masks = serialization.from_state_dict(masks, resumed["masks"]["q_network"])
        acting_weights = serialization.from_state_dict(acting_weights, resumed["acting_weights"])
        c, lp = resumed["counters"], resumed["loop"]
        start_step, grad_steps, memory_resets, mask_updates = c["global_step"], c["grad_steps"], c["memory_resets"], c["mask_updates"]
        prune_due, last_return, obs = lp["prune_due"], lp["last_return"], np.asarray(lp["obs"])
        if lp["pending"] is not None:
            loss, q_mean = jnp.asarray(lp["pending"]["loss"]), jnp.asarray(lp["pending"]["q_mean"])
        if lp["probe_batch"] is not None:
            probe_batch = Batch(**{k: np.asarray(v) for k, v in lp["probe_batch"].items()})
        if lp["wsr_reference"] is not None:
            ref = lp["wsr_reference"]
            like = jax.device_get(acting_weights)
            wsr_reference = (serialization.from_state_dict(like, ref["weights"]), serialization.from_state_dict(like, ref["grads"]),
                             None if ref["shrinking"] is None else np.asarray(ref["shrinking"]))
        rb.rng.bit_generator.state = json.loads(resumed["numpy_rng"])
        restore_host_state(env, resumed["host_state"])
        mem = resumed["memory"]
        for f in mem["files"]:
            with np.load(os.path.join(ckpt_dir, "memory", f)) as rows:
                rb.write_rows(dict(rows))
        rb.next_slot, rb.oldest, rb.current_start = int(mem["next_slot"]), int(mem["oldest"]), int(mem["current_start"])
        saved_rows, previous_files = list(mem["files"]), list(mem["files"])
        print(f"resumed from {ckpt_path} at step {start_step} (of {args.total_timesteps})", flush=True)
    start_time, window_time, window_step = time.time(), time.time(), start_step

    for global_step in range(start_step + 1, args.total_timesteps + 1):
        epsilon = linear_schedule(args.start_e, args.end_e, args.exploration_steps, global_step)
        if random.random() < epsilon:
            action = env.action_space.sample()
        else:
            action = int(greedy(acting_weights, obs[None])[0])
        next_obs, reward, terminated, truncated, info = env.step(action)
        rb.add(action, reward, next_obs, terminated)
        obs = next_obs
        if terminated or truncated:
            if "episode" in info:  # a whole game is over (not only a life)
                last_return = float(info["episode"]["r"])
                writer.add_scalar("charts/episodic_return", last_return, global_step)
                writer.add_scalar("charts/episodic_length", int(info["episode"]["l"]), global_step)
            obs, _ = env.reset()
            rb.start_episode(obs)

        # Periodic memory reset (Section 5)
        if args.memory_reset and global_step % args.memory_reset_interval == 0 and global_step < args.total_timesteps:
            rb.clear()
            memory_resets += 1
            writer.add_scalar("charts/memory_resets", memory_resets, global_step)

        # Learning
        min_memory = args.collection_after_reset if memory_resets else args.learning_starts
        trained = global_step > args.learning_starts and rb.size >= max(min_memory, args.batch_size) and \
            global_step % args.train_frequency == 0
        if trained:
            state, acting_weights, loss, q_mean = update(state, masks, rb.sample(args.batch_size))
            grad_steps += 1
        if global_step > args.learning_starts and global_step % args.target_network_frequency == 0:
            state = state._replace(target_params=state.q_params)

        # Dense-to-sparse pruning on the polynomial schedule; a mask update due where no gradient
        # step happens waits for the next one (as in plad_sac_jax.py)
        if sparse:
            prune_due |= cp.is_prune_step(global_step, args.prune_start, args.prune_end, args.prune_freq)
        if prune_due and trained:
            counts = cp.target_counts(target_density, masks, global_step, args.prune_start, args.prune_end)
            state, masks = prune(state, masks, counts, jax.random.fold_in(prune_key, global_step))
            acting_weights = used(state.q_params, masks)
            mask_updates += 1
            prune_due = False

        # Plasticity metrics (Section 4): WSR, gradient shrinkage, overlap, every k steps
        if args.track_wsr_freq and global_step % args.track_wsr_freq == 0 and rb.can_sample(args.probe_batch_size):
            if probe_batch is None:
                probe_batch = rb.sample(args.probe_batch_size)
            weights = jax.device_get(used(state.q_params, masks))
            grads = jax.device_get(probe_gradient(state, masks, probe_batch))
            if wsr_reference is not None:
                old_weights, old_grads, old_shrinking = wsr_reference
                layers = cp.layer_wsr(weights, old_weights)
                grad_layers = cp.layer_wsr(grads, old_grads)
                writer.add_scalar("plasticity/wsr", cp.model_wsr(layers), global_step)
                writer.add_scalar("plasticity/wsr_mean", float(np.mean(list(layers.values()))), global_step)
                writer.add_scalar("plasticity/grad_shrinkage", cp.model_wsr(grad_layers), global_step)
                writer.add_scalar("plasticity/grad_shrinkage_mean", float(np.mean(list(grad_layers.values()))), global_step)
                for name, value in layers.items():
                    writer.add_scalar(f"plasticity/wsr/{name}", value, global_step)
                shrinking = cp.shrinking_set(weights, old_weights)
                if old_shrinking is not None:
                    writer.add_scalar("plasticity/overlap", cp.overlap_coefficient(shrinking, old_shrinking), global_step)
                wsr_reference = (weights, grads, shrinking)
            else:
                wsr_reference = (weights, grads, None)

        # Logging
        if global_step % args.log_freq == 0:
            now = time.time()
            writer.add_scalar("charts/SPS", (global_step - window_step) / (now - window_time), global_step)
            window_time, window_step = now, global_step
            writer.add_scalar("charts/epsilon", epsilon, global_step)
            writer.add_scalar("charts/buffer_size", rb.size, global_step)
            if loss is not None:
                if not np.isfinite(float(loss)):
                    stop_nonfinite(global_step, "losses/td_loss")
                writer.add_scalar("losses/td_loss", float(loss), global_step)
                writer.add_scalar("losses/q_values", float(q_mean), global_step)
                loss = None
            if sparse or args.dwr:
                writer.add_scalar("sparsity/q_network", cp.sparsity_report(masks)["total"], global_step)
        if (args.checkpoint_freq and global_step % args.checkpoint_freq == 0) or stop.signum is not None:
            try:
                checkpoint(global_step)
            except OSError as e:
                raise SystemExit(f"error: step {global_step}: checkpoint not written to {ckpt_dir} ({e.strerror}); "
                                 "the previous checkpoint is intact")
        if stop.signum is not None:
            writer.close()
            print(f"stopped by {signal.Signals(stop.signum).name} after step {global_step}; checkpoint written. "
                  f"Continue with: python {os.path.basename(__file__)} --resume {run_dir}", flush=True)
            raise SystemExit(EXIT_STOPPED)
        if global_step % args.progress_freq == 0:
            sparsity = cp.sparsity_report(masks)["total"] if sparse else 0.0
            elapsed = time.time() - start_time
            eta = elapsed / (global_step - start_step) * (args.total_timesteps - global_step)
            print(f"step {global_step:>8d}/{args.total_timesteps}  SPS {(global_step - start_step) / elapsed:6.1f}  "
                  f"elapsed {format_duration(elapsed)}  ETA {format_duration(eta)}  "
                  f"return {last_return:7.1f}  epsilon {epsilon:.3f}  sparsity {sparsity:.3f}  memory {rb.size}  "
                  f"resets {memory_resets}", flush=True)

    if args.save_model:
        model_path = os.path.join(run_dir, f"{args.exp_name}.cleanrl_model")
        save_atomic(model_path, serialization.to_bytes(used(state.q_params, masks)))
        print(f"model saved to {model_path}")
    # The run reached --total-timesteps: sweep.py skips it and report.py counts it as finished
    save_atomic(os.path.join(run_dir, "done.json"), json.dumps({"total_timesteps": args.total_timesteps}).encode())
    env.close()
    writer.close()
    return run_dir


if __name__ == "__main__":
    main(tyro.cli(Args))
