"""CleanRL's conventions: --track (W&B, offline here), evaluating a saved model, videos."""
import glob
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--env-id", "Hopper-v4", "--learning-starts", "500", "--hidden-dim", "16", "--batch-size", "16",
        "--eval-freq", "0", "--log-freq", "300", "--checkpoint-freq", "600", "--collection-after-reset", "100"]


def script(*argv, env=None, timeout=600):
    return subprocess.run([sys.executable, "plad_sac_jax.py", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env, stdin=subprocess.DEVNULL)


def wandb_records(run_dir):
    """The offline W&B sessions of a run folder: [(run id, the bytes of its .wandb file)], oldest first."""
    paths = sorted(glob.glob(os.path.join(run_dir, "wandb", "offline-run-*", "run-*.wandb")))
    return [(os.path.basename(p)[len("run-"):-len(".wandb")], open(p, "rb").read()) for p in paths]


@pytest.mark.slow
def test_track_logs_config_and_scalars_offline_and_a_resume_continues_the_same_wandb_run(tmp_path):
    env = {**os.environ, "WANDB_MODE": "offline"}
    done = script(*TINY, "--total-timesteps", "1200", "--track", "--runs-dir", str(tmp_path), "--run-name", "r", env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    run_dir = tmp_path / "r"
    records = wandb_records(run_dir)
    (run_id, data), = records
    assert open(run_dir / "wandb_id").read() == run_id
    assert b"losses/qf1_loss" in data and b"charts/SPS" in data  # the scalars, as TensorBoard gets them
    assert b"prune_method" in data and b"wandb_project_name" in data  # the config: the run's arguments
    resumed = script("--resume", str(run_dir), "--total-timesteps", "1500", env=env)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert [i for i, _ in wandb_records(run_dir)] == [run_id, run_id]  # a second session of the same W&B run


def test_track_without_a_login_is_one_line_before_anything_is_written(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB")}
    env.update(HOME=str(tmp_path / "home"), WANDB_CONFIG_DIR=str(tmp_path / "home"))
    result = script(*TINY, "--total-timesteps", "1200", "--track", "--runs-dir", str(tmp_path / "runs"), env=env, timeout=300)
    assert result.returncode != 0
    assert result.stderr.strip().splitlines()[-1].startswith("error: --track: not logged in to Weights & Biases")
    assert "Traceback" not in result.stderr and not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_capture_video_records_every_video_freq_th_evaluation_and_eval_model_reads_the_saved_model(tmp_path):
    """Four evaluations (every 500 of 2000 steps), --video-freq 2: the first and the third are recorded,
    not all four. --eval-model then reports the saved actor's sparsity (static 0.9: sparse from the start, so
    one update at the last step is enough; InvertedPendulum's episodes are short, and each
    frame rendered here takes about 0.3 s), the same as the sparse file's."""
    result = script("--env-id", "InvertedPendulum-v4", "--hidden-dim", "16", "--prune-method", "static", "--learning-starts", "1999",
                    "--total-timesteps", "2000", "--eval-freq", "500", "--eval-episodes", "2", "--capture-video",
                    "--video-freq", "2", "--save-model", "--runs-dir", str(tmp_path), "--run-name", "r")
    assert result.returncode == 0, result.stderr[-2000:]
    videos = sorted(os.listdir(tmp_path / "r" / "videos"))
    assert [v.split("-episode")[0] for v in videos] == ["eval-step00000500", "eval-step00001500"]
    assert all(os.path.getsize(tmp_path / "r" / "videos" / v) > 0 for v in videos)
    model = tmp_path / "r" / "plad_sac_jax.cleanrl_model"
    evaluated = script("--eval-model", str(model), "--eval-episodes", "3")
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]
    line = evaluated.stdout.strip().splitlines()[-1]
    assert "InvertedPendulum-v4, 3 episodes: return" in line and " ± " in line and "sparsity actor 0.000" not in line
    from plad_utils import sparse_actor
    assert f"sparsity actor {sparse_actor.file_sparsity(str(tmp_path / 'r' / 'plad_sac_jax.sparse.npz')):.3f}," in line
    missing = script("--eval-model", str(tmp_path / "nope.cleanrl_model"))
    assert missing.returncode != 0 and missing.stderr.strip().splitlines()[-1].startswith("error: --eval-model")


def test_dqn_eval_model_plays_whole_games_records_one_and_reports_the_zeros_of_the_saved_weights(tmp_path):
    """A saved Q-network whose fc1 kernel is all zeros: the printed sparsity is fc1's share of the kernel weights
    (0.970, counted from the Nature CNN's shapes; with the biases counted it would be 0.969), the first game is
    recorded; a training run refuses --capture-video (it plays no evaluation games) before writing anything."""
    import json

    import jax
    import numpy as np
    from flax import serialization

    import plad_dqn_jax as dqn
    q_network = dqn.QNetwork(4, "relu")  # Breakout's 4 actions
    weights = jax.tree_util.tree_map(np.array, q_network.init(jax.random.PRNGKey(0), np.zeros((1, 4, 84, 84), np.uint8)))
    weights["params"]["fc1"]["kernel"][:] = 0.0
    for layer in weights["params"].values():
        layer["bias"][:] = 1.0  # (flax starts them at zero)
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "plad_dqn_jax.cleanrl_model").write_bytes(serialization.to_bytes(weights))
    (tmp_path / "r" / "args.json").write_text(json.dumps({"env_id": "BreakoutNoFrameskip-v4", "seed": 3}))
    kernels = {"conv1": 8 * 8 * 4 * 32, "conv2": 4 * 4 * 32 * 64, "conv3": 3 * 3 * 64 * 64, "fc1": 3136 * 512, "q_head": 512 * 4}
    expected = kernels["fc1"] / sum(kernels.values())
    argv = [sys.executable, "plad_dqn_jax.py", "--eval-model", str(tmp_path / "r" / "plad_dqn_jax.cleanrl_model"),
            "--eval-episodes", "2", "--capture-video"]
    result = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
    assert result.returncode == 0, result.stderr[-2000:]
    line = result.stdout.strip().splitlines()[-1]
    assert "BreakoutNoFrameskip-v4, 2 games, epsilon 0.05: return" in line
    assert line.split("sparsity q_network ")[1].startswith(f"{expected:.3f}")
    assert os.listdir(tmp_path / "r" / "videos" / "eval-model") == ["eval-episode-0.mp4"]
    other = subprocess.run([sys.executable, "plad_sac_jax.py", *argv[2:]], cwd=ROOT, capture_output=True, text=True,
                           timeout=300, stdin=subprocess.DEVNULL)  # a DQN model given to the SAC script
    assert other.returncode != 0 and other.stderr.strip().splitlines()[-1].startswith("error: --eval-model")
    refused = subprocess.run([sys.executable, "plad_dqn_jax.py", "--capture-video", "--runs-dir", str(tmp_path / "runs")],
                             cwd=ROOT, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert refused.returncode != 0 and refused.stderr.strip().splitlines()[-1].startswith("error: --capture-video")
    assert not (tmp_path / "runs").exists()
