"""CleanRL's conventions: --track (W&B, offline here), evaluating a saved model, videos."""
import glob
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--env-id", "Hopper-v4", "--learning-starts", "500", "--hidden-dim", "16", "--batch-size", "16",
        "--eval-freq", "0", "--log-freq", "300", "--checkpoint-freq", "600"]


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
