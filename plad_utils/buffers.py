"""The replay buffers of the training scripts, as CleanRL's scripts import Stable-Baselines3's: preallocated
numpy arrays used as rings, sampled uniformly with their own generator, and saved in pieces by the run
plumbing's checkpoints (`capacity`, `live_rows()`, `rows(first, last)`, `write_rows(rows)`).

What the algorithms do to them stays in the scripts: PlaD's memory reset calls `clear()` (Section 5), RLx2's
dynamic buffer `drop_oldest()`, its n-step target samples `nstep` consecutive transitions.
"""

from typing import NamedTuple, Optional

import numpy as np


# --- SAC's replay buffer (plad_sac_jax.py): preallocated numpy arrays ------------------------------------------------------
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

    FIELDS = ("obs", "next_obs", "actions", "policy_actions", "rewards", "terminations", "episode_ends")
    COUNTERS = ("written", "size")  # with the rows and `rng`, what a checkpoint stores (plad_utils.run.Run)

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

    @property
    def nbytes(self) -> int:
        """The arrays' bytes once full (numpy's zeros take memory only as rows are written)."""
        return sum(getattr(self, k).nbytes for k in self.FIELDS)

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

    def live_rows(self) -> tuple:
        """(first, last): the live transitions are the first..last-1 ever added."""
        return self.written - self.size, self.written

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



# --- DQN's replay memory (plad_dqn_jax.py): each 84x84 frame stored once, stacks rebuilt at sampling -------------
class FrameBatch(NamedTuple):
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
    COUNTERS = ("next_slot", "oldest", "current_start")  # with the rows and `rng`, what a checkpoint stores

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

    def sample(self, batch_size: int, rng: Optional[np.random.Generator] = None) -> FrameBatch:
        """A uniform batch of valid transitions, drawn with the memory's own generator unless `rng`
        is given (the diagnostics draw with their own, so logging changes no training batch)."""
        rng = self.rng if rng is None else rng
        slots = np.empty(0, np.int64)
        while len(slots) < batch_size:
            draw = rng.integers(self.oldest, self.next_slot, 2 * batch_size)
            slots = np.concatenate([slots, draw[self.valid(draw)]])
        slots = slots[:batch_size]
        rows = slots % self.capacity
        obs, next_obs = self._stacks(slots)
        return FrameBatch(obs, self.actions[rows].astype(np.int32), self.rewards[rows], next_obs,
                     self.terminations[rows].astype(np.float32))

    FIELDS = ("frames", "actions", "rewards", "terminations", "has_transition", "episode_start")

    def rows(self, first: int, last: int) -> dict:
        """Slots first..last-1, for a checkpoint: views of the arrays, so [first, last) must not
        wrap around the ring (see ring_pieces)."""
        start = first % self.capacity
        assert last - first <= self.capacity - start, "a range that wraps around the ring"
        return {"first": np.int64(first), "last": np.int64(last),
                **{k: getattr(self, k)[start:start + last - first] for k in self.FIELDS}}

    def live_rows(self) -> tuple:
        """(first, last): the slots a resume needs are first..last-1."""
        return max(self.oldest, self.next_slot - self.capacity), self.next_slot

    def write_rows(self, saved: dict):
        rows = np.arange(int(saved["first"]), int(saved["last"])) % self.capacity
        for k in self.FIELDS:
            getattr(self, k)[rows] = saved[k]

    def can_sample(self, n: int = 1) -> bool:
        slots = np.arange(self.oldest, self.next_slot)
        return int(self.valid(slots[-4 * n:]).sum()) >= n if len(slots) else False


