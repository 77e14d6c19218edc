"""The MuJoCo envs of plad_sac_jax.py: making them (gymnasium's MuJoCo and the DeepMind Control Suite through
shimmy), the evaluation envs and their videos, --eval-model, and the env state an exact resume needs.

TRY NOT TO MODIFY, unless you move the SAC to another env suite: then this is the file to copy and change.
"""

import dataclasses
import json
import os
import sys
from typing import Callable, Optional

import gymnasium as gym
import numpy as np

import common_prune as cp
from plad_utils.checkpoints import read_saved_model, rng_state, set_rng_state
from plad_utils.flags import fail


# --- Making the MuJoCo envs (SAC) -----------------------------------------------------------------------
DM_CONTROL = "dm_control/"  # the DeepMind Control Suite's ids through shimmy (App. A, Fig. 23): dm_control/cheetah-run-v0


def gym_make(env_id: str, **kwargs) -> gym.Env:
    """gym.make, and for a DeepMind Control Suite task (shimmy) its dict observation flattened into one vector.
    Gymnasium's warning that the v4 MuJoCo envs are out of date is left out: v4 is what the paper's tables
    ran (v5 changed the envs' defaults), and it printed on every run. An env that cannot be made (a MuJoCo
    build or MUJOCO_GL that does not load) is one line."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*is out of date", category=DeprecationWarning)
            if env_id.startswith(DM_CONTROL):
                register_dm_control()
                return gym.wrappers.FlattenObservation(gym.make(env_id, **kwargs))
            return gym.make(env_id, **kwargs)
    except (RuntimeError, ImportError, OSError, AttributeError) as e:
        gl = os.environ.get("MUJOCO_GL")
        fail(f"--env-id {env_id}: the env cannot be made ({type(e).__name__}: {e})"
             + (f"; MUJOCO_GL={gl}: try MUJOCO_GL=egl, or unset it" if gl else ""))


def register_dm_control():
    import warnings

    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.ERROR)  # (dm_control's models warn of a deprecated attribute, 11 lines an env)
    with warnings.catch_warnings():  # (dm_control looks for a display at import, which a headless machine lacks)
        warnings.simplefilter("ignore")
        import shimmy
    gym.register_envs(shimmy)


def check_mujoco_env_id(env_id: str, capture_video: bool = False):
    """--env-id of the SAC script: a gymnasium MuJoCo env or a DeepMind Control Suite task, or one line. With
    --capture-video MUJOCO_GL is set (egl, unless set) first: dm_control picks its OpenGL backend at import."""
    if capture_video:
        os.environ.setdefault("MUJOCO_GL", "egl")
    if env_id.startswith(DM_CONTROL):
        register_dm_control()
    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        fail(f"--env-id {env_id!r} is not a registered gymnasium env (e.g. HalfCheetah-v4, Hopper-v4, Walker2d-v4, Ant-v4, "
             f"{DM_CONTROL}cheetah-run-v0)")
    if "mujoco" not in str(spec.entry_point) and not (env_id.startswith(DM_CONTROL) and "suite_env" in str(spec.entry_point)):
        fail(f"--env-id {env_id!r} is not a MuJoCo env; allowed: gymnasium MuJoCo ids such as Hopper-v4, Ant-v4, and "
             f"the DeepMind Control Suite's tasks such as {DM_CONTROL}cheetah-run-v0")


# --- Evaluation envs and videos (SAC: gymnasium MuJoCo and the DeepMind Control Suite) --------------------------
def check_rendering(env_id: str):
    """--capture-video: MuJoCo renders headless with EGL here (osmesa fails); one line, before anything is written."""
    import gc

    os.environ.setdefault("MUJOCO_GL", "egl")
    problem = None
    # (a renderer that failed half-made raises in its __del__ as it is collected: that traceback is no news)
    hook, sys.unraisablehook = sys.unraisablehook, lambda unraisable: None
    try:
        probe = gym_make(env_id, render_mode="rgb_array")
        probe.reset(seed=0)
        probe.render()
        probe.close()
    except Exception as e:  # (the GL backends raise many kinds)
        problem = f"{type(e).__name__}: {e}"
    finally:
        probe = None
        gc.collect()
        sys.unraisablehook = hook
    if problem is None:
        return
    fail(f"--capture-video: {env_id} cannot render with MUJOCO_GL={os.environ['MUJOCO_GL']} ({problem}); "
         "try another MUJOCO_GL (egl, osmesa, glfw) or drop --capture-video")


class EvalEnvs(gym.vector.SyncVectorEnv):
    """--eval-episodes envs stepped in parallel (reset with `seed`, if given); with --capture-video the first one
    (gymnasium's RecordVideo) records the first episode after `record_next()`, into `video_dir`."""

    def __init__(self, args, video_dir: str, seed: Optional[int] = None):
        self.args, self.video_due = args, False

        def due(_episode: int) -> bool:
            recording, self.video_due = self.video_due, False
            return recording

        def recorded():
            return gym.wrappers.RecordVideo(gym_make(args.env_id, render_mode="rgb_array"), video_dir,
                                            episode_trigger=due, name_prefix="eval")
        fns = [lambda: gym_make(args.env_id) for _ in range(args.eval_episodes)]
        if args.capture_video:
            fns[0] = recorded
        super().__init__(fns)
        if seed is not None:
            self.reset(seed=seed)

    def record_next(self, name_prefix: str = "eval"):
        """--capture-video: record the next episode of the first env, as {name_prefix}-episode-N.mp4."""
        self.video_due = True
        self.envs[0].name_prefix = name_prefix  # (RecordVideo's file name)

    def mean_return(self, policy, step: int) -> float:
        """A training evaluation at `step`: the mean return of one episode in each env under `policy`; with
        --capture-video the first of each --video-freq-th evaluation (the first one included) is recorded."""
        if self.args.capture_video and (step // self.args.eval_freq - 1) % self.args.video_freq == 0:
            self.record_next(f"eval-step{step:08d}")
        return float(episode_returns(self, policy).mean())

    def rng_states(self) -> list:
        """Each env's RNG state, for a checkpoint (exact resume: the next evaluation's episodes)."""
        return [env_rng_state(e.unwrapped.np_random) for e in self.envs]

    def set_rng_states(self, states: list):
        for e, saved in zip(self.envs, states):
            set_env_rng_state(e.unwrapped.np_random, saved)


def episode_returns(envs: gym.vector.SyncVectorEnv, policy, seed: Optional[int] = None) -> np.ndarray:
    """The return of one episode in each of the envs, run in parallel under `policy` (observations -> actions)."""
    obs, _ = envs.reset(seed=seed)
    returns, running = np.zeros(envs.num_envs), np.ones(envs.num_envs, bool)
    while running.any():
        obs, rewards, terminations, truncations, _ = envs.step(np.asarray(policy(obs)))
        returns += rewards * running
        running &= ~(terminations | truncations)
    return returns


def evaluate_saved_policy(args, args_type: type, policy_of: Callable) -> str:
    """--eval-model of a MuJoCo script (SAC): the saved model's deterministic policy, `policy_of(the run's Args,
    the saved model, the env's action space)` (observations -> actions), for --eval-episodes episodes of the
    run's env, of their own seeds (unlike training's evaluations); prints the mean ± std return and each saved
    network's sparsity. Returns the model's run folder."""
    path = args.eval_model
    try:
        run_dir, run_args, model = read_saved_model(path, args_type)
        probe = gym_make(run_args.env_id)
        policy = policy_of(run_args, model, probe.action_space)
        policy(np.zeros((1, *probe.observation_space.shape), np.float32))  # (the model fits the env)
        probe.close()
    except Exception as e:  # (a file of another script, or damaged: flax and the env raise many kinds)
        fail(f"--eval-model {path!r}: not a saved model of this script beside its run's args.json ({type(e).__name__}: {e})")
    if args.capture_video:
        check_rendering(run_args.env_id)
    video_dir = os.path.join(run_dir, "videos", "eval-model")
    envs = EvalEnvs(dataclasses.replace(run_args, eval_episodes=args.eval_episodes, capture_video=args.capture_video),
                    video_dir)
    if args.capture_video:
        envs.record_next()
    returns = episode_returns(envs, policy, seed=run_args.seed + 20_000)
    envs.close()
    sparsity = ", ".join(f"{net} {cp.weight_sparsity(weights):.3f}" for net, weights in model.items())
    print(f"{path}: {run_args.env_id}, {args.eval_episodes} episodes: return {returns.mean():.1f} ± {returns.std():.1f} "
          f"(min {returns.min():.1f}, max {returns.max():.1f}); sparsity {sparsity}"
          + (f"; videos in {video_dir}" if args.capture_video else ""))
    return run_dir


# --- The env state exact resume needs: gymnasium MuJoCo and the DeepMind Control Suite (SAC) -----------
def find_wrapper(env: gym.Env, kind: type):
    while not isinstance(env, kind):
        env = env.env
    return env


def env_rng_state(random) -> str:
    """An env's RNG as text: gymnasium's Generator, or the RandomState of a DeepMind Control Suite task."""
    if isinstance(random, np.random.Generator):
        return rng_state(random)
    state = random.get_state(legacy=False)
    return json.dumps({**state, "state": {"key": state["state"]["key"].tolist(), "pos": state["state"]["pos"]}})


def set_env_rng_state(random, state: str):
    if isinstance(random, np.random.Generator):
        return set_rng_state(random, state)
    saved = json.loads(state)
    saved["state"]["key"] = np.asarray(saved["state"]["key"], np.uint32)
    random.set_state(saved)


def is_control_suite(env: gym.Env) -> bool:
    """A DeepMind Control Suite task through shimmy (its MuJoCo structs are in a dm_control Physics), not a
    gymnasium MuJoCo env."""
    return not hasattr(env.unwrapped, "model")


def mujoco_structs(env: gym.Env) -> tuple:
    """(MjModel, MjData) of a gymnasium MuJoCo env or of a DeepMind Control Suite task (its Physics)."""
    u = env.unwrapped
    if is_control_suite(env):
        return u._env.physics.model.ptr, u._env.physics.data.ptr
    return u.model, u.data


def model_arrays(model) -> dict:
    """The arrays of an MjModel: a DeepMind Control Suite task moves its targets in the model at each
    episode's start (reacher's target, fish's, the quadruped's terrain), so the model is part of the state;
    all but the textures (about 12 MB, for rendering only, and no task changes them): 20-200 kB."""
    return {name: np.array(value) for name in dir(model) if not name.startswith("_") and name != "tex_data"
            and isinstance(value := getattr(model, name), np.ndarray)}


def mujoco_env_state(env: gym.Env) -> dict:
    """All that the next steps of a (wrapped) MuJoCo env depend on: MuJoCo's full integration state
    (qpos, qvel, act, warm start, time, ...), the env's and its action space's RNGs, the episode's step
    count (gymnasium's time limit, or the Control Suite's own) and the episode statistics of the
    episode in progress; for a Control Suite task also its model's arrays."""
    import mujoco

    u = env.unwrapped
    model, data = mujoco_structs(env)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    physics = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, physics, spec)
    stats = find_wrapper(env, gym.wrappers.RecordEpisodeStatistics)
    saved = {"physics": physics, "np_random": env_rng_state(u.np_random), "action_space": rng_state(u.action_space.np_random),
             "episode_return": float(stats.episode_returns), "episode_length": int(stats.episode_lengths)}
    if is_control_suite(env):
        return {**saved, "elapsed_steps": u._env._step_count, "reset_next_step": u._env._reset_next_step,
                "model": model_arrays(model)}
    return {**saved, "elapsed_steps": find_wrapper(env, gym.wrappers.TimeLimit)._elapsed_steps}


def restore_mujoco_env_state(env: gym.Env, saved: dict):
    """Put back what mujoco_env_state took; one line if the saved state does not fit this env."""
    try:
        _restore_mujoco_env_state(env, saved)
    except (ValueError, KeyError, TypeError, IndexError) as e:
        fail(f"--resume: the checkpoint's env state does not fit this env ({type(e).__name__}: {e})")


def _restore_mujoco_env_state(env: gym.Env, saved: dict):
    import mujoco

    u = env.unwrapped
    model, data = mujoco_structs(env)
    if is_control_suite(env):  # its model, then the state, then what its next step expects computed
        for name, value in saved["model"].items():
            getattr(model, name)[...] = np.asarray(value)
    mujoco.mj_setState(model, data, np.asarray(saved["physics"]), mujoco.mjtState.mjSTATE_INTEGRATION)
    set_env_rng_state(u.np_random, saved["np_random"])
    set_rng_state(u.action_space.np_random, saved["action_space"])
    if is_control_suite(env):
        mujoco.mj_step1(model, data)  # (dm_control steps as mj_step2 then mj_step1: the positions' stage is current)
        u._env._step_count, u._env._reset_next_step = int(saved["elapsed_steps"]), bool(saved["reset_next_step"])
    else:
        find_wrapper(env, gym.wrappers.TimeLimit)._elapsed_steps = int(saved["elapsed_steps"])
    stats = find_wrapper(env, gym.wrappers.RecordEpisodeStatistics)
    stats.episode_returns, stats.episode_lengths = np.float64(saved["episode_return"]), int(saved["episode_length"])
