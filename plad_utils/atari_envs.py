"""The Atari envs of plad_dqn_jax.py: the two wrappers gymnasium lacks (CleanRL takes them from
Stable-Baselines3), and the state of an ALE env and its wrappers that an exact resume needs, as plain data.

TRY NOT TO MODIFY, unless you move the DQN to another env suite: then this is the file to copy and change.
"""

import collections
import json
import random

import gymnasium as gym
import numpy as np

from plad_utils.flags import fail


# --- Atari wrappers gymnasium has none of (DQN; CleanRL takes them from Stable-Baselines3) -------------------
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


# --- The env state exact resume needs: an ALE Atari env and its wrappers (DQN), as plain data ---------------
# (no pickle: ALE's own serialized state is bytes that ALE parses, and everything else is arrays and numbers)
ALE_WRAPPER_STATE = {  # wrapper class name -> the attributes its next steps depend on
    "RecordEpisodeStatistics": ("episode_returns", "episode_lengths"),
    "AtariPreprocessing": ("obs_buffer", "lives", "game_over"),
    "EpisodicLife": ("lives", "game_over"),
    "FrameStackObservation": ("obs_queue",),
}


def wrapper_chain(env):
    while True:
        yield env
        if not hasattr(env, "env"):
            return
        env = env.env


def ale_env_state(env, python_random: random.Random = random) -> dict:
    """The training env (ALE's state with its RNG, the env's and its action space's RNGs, each wrapper's
    episode state: frame stack, max-pool buffer, lives) and Python's `random` (epsilon-greedy), as plain data."""
    u = env.unwrapped
    wrappers = []
    for w in wrapper_chain(env):
        saved = {}
        for a in ALE_WRAPPER_STATE.get(type(w).__name__, ()):
            value = getattr(w, a)
            saved[a] = np.stack(list(value)) if isinstance(value, (list, collections.deque)) else np.asarray(value)
        wrappers.append({"type": type(w).__name__, "state": saved})
    version, internal, gauss = python_random.getstate()
    return {"ale": np.frombuffer(u.ale.cloneState(include_rng=True).serialize(), np.uint8),
            "np_random": json.dumps(u.np_random.bit_generator.state),
            "action_space": json.dumps(u.action_space.np_random.bit_generator.state), "wrappers": wrappers,
            "random": {"version": version, "internal": np.asarray(internal, np.int64),
                       "gauss": "none" if gauss is None else float(gauss)}}


def restore_ale_env_state(env, saved: dict, python_random: random.Random = random):
    """Put back what ale_env_state took; one line if the saved state does not fit this env (its wrappers, its
    shapes, or ALE's own parse of its bytes)."""
    try:
        _restore_ale_env_state(env, saved, python_random)
    except (ValueError, KeyError, TypeError, IndexError, SystemError) as e:  # (ALE's parse raises SystemError)
        fail(f"--resume: the checkpoint's env state does not fit this env ({type(e).__name__}: {e})")


def _restore_ale_env_state(env, saved: dict, python_random: random.Random):
    import ale_py

    u = env.unwrapped
    chain = list(wrapper_chain(env))
    if [w["type"] for w in saved["wrappers"]] != [type(w).__name__ for w in chain]:
        raise ValueError("the saved env state is of another chain of wrappers")
    for w, entry in zip(chain, saved["wrappers"]):
        for a, value in entry["state"].items():
            current, value = getattr(w, a), np.asarray(value)
            if isinstance(current, (list, collections.deque)):
                if value.shape[1:] != np.shape(current[0]) or len(value) != len(current):
                    raise ValueError(f"the saved {a} of {entry['type']} has shape {value.shape}")
                current.clear() if isinstance(current, collections.deque) else None
                if isinstance(current, collections.deque):
                    current.extend(np.array(v) for v in value)
                else:
                    for i, v in enumerate(value):
                        current[i][...] = v
            else:
                setattr(w, a, type(current)(value.item()) if np.ndim(current) == 0 else np.array(value))
    u.ale.restoreState(ale_py.ALEState(np.asarray(saved["ale"], np.uint8).tobytes()))
    u.np_random.bit_generator.state = json.loads(saved["np_random"])
    u.action_space.np_random.bit_generator.state = json.loads(saved["action_space"])
    r = saved["random"]
    python_random.setstate((int(r["version"]), tuple(int(x) for x in np.asarray(r["internal"])),
                            None if r["gauss"] == "none" else float(r["gauss"])))
