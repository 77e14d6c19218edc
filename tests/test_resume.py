"""Resume (plad_sac_jax.py --resume): a run killed after a checkpoint and resumed ends with the
same parameters, masks and logged scalars, bit for bit, as the run that was never stopped. Bugs
caught: any piece of the state a step depends on (buffer, env physics and RNGs, time-limit
counter, eval env seeds, JAX keys, the pending losses, the pruning schedule's due flag) left out
of the checkpoint or put back wrong; TensorBoard points duplicated after a resume."""

import glob
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from flax import serialization

from plad_utils.checkpoints import checkpoint_bytes, read_checkpoint
from plad_utils.run import make_run_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# PlaD in its default (reference) reading: LayerNorm DWR, pruning on the gradient-step clock,
# memory resets at 500 and 1000 with uncounted refills; a reset, mask updates and an evaluation
# fall between the checkpoint at 600 and the end at 1200
FLAGS = ["--env-id", "Hopper-v4", "--total-timesteps", "1200", "--learning-starts", "200", "--batch-size", "32",
         "--hidden-dim", "32", "--prune-start", "300", "--prune-end", "1100", "--prune-freq", "100",
         "--memory-reset-interval", "500", "--collection-after-reset", "100", "--eval-freq", "300",
         "--eval-episodes", "2", "--log-freq", "100", "--track-wsr-freq", "300", "--progress-freq", "100",
         "--checkpoint-freq", "600"]


def start(runs, name, *extra):
    return subprocess.Popen([sys.executable, "plad_sac_jax.py", *FLAGS, "--runs-dir", str(runs), "--run-name", name, *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def resume(run_dir, *extra):
    return subprocess.run([sys.executable, "plad_sac_jax.py", "--resume", str(run_dir), *extra], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def wait_for(path, proc, timeout=600):
    t0 = time.time()
    while not os.path.exists(path):
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.time() - t0 < timeout
        time.sleep(0.05)


def final_checkpoint(run_dir):
    return read_checkpoint(os.path.join(run_dir, "checkpoints", "step_00001200.msgpack"))


def logged(run_dir) -> dict:
    ea = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    ea.Reload()
    return {tag: [(e.step, e.value) for e in ea.Scalars(tag)] for tag in ea.Tags()["scalars"] if tag != "charts/SPS"}


def assert_same_run(a, b):
    ca, cb = final_checkpoint(a), final_checkpoint(b)
    for part in ("state", "masks", "acting_weights"):
        flat_a = {k: v for k, v in serialization.to_state_dict(ca[part]).items()}
        leaves_a, leaves_b = (jax_leaves(c[part]) for c in (ca, cb))
        assert len(leaves_a) == len(leaves_b) > 0 and flat_a is not None
        for x, y in zip(leaves_a, leaves_b):
            np.testing.assert_array_equal(x, y)
    assert ca["loop"] == cb["loop"]
    la, lb = logged(a), logged(b)
    assert la.keys() == lb.keys()
    for tag in la:  # (the same events in the same order: a step logged again after the resume would differ;
        assert la[tag] == lb[tag], tag  # episodes that end in an uncounted refill share the reset's step in both)


def jax_leaves(tree):
    import jax
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    proc = start(runs, "straight")
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-2000:]
    return runs / "straight"


@pytest.mark.slow
def test_sigkill_after_a_checkpoint_then_resume_is_bit_exact(tmp_path, straight):
    proc = start(tmp_path, "killed")
    wait_for(tmp_path / "killed" / "checkpoints" / "step_00000600.msgpack", proc)
    time.sleep(0.5)  # let it log a few steps past the checkpoint, which the resume must purge
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not os.path.exists(tmp_path / "killed" / "checkpoints" / "step_00001200.msgpack")
    out = resume(tmp_path / "killed")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "resumed from" in out.stdout and "at step 600" in out.stdout
    assert_same_run(straight, tmp_path / "killed")


@pytest.mark.slow
def test_a_time_limits_sigusr2_then_sigterm_stop_with_a_checkpoint_and_resume_is_bit_exact(tmp_path, straight):
    """At a SLURM time limit the run gets the scheduler's SIGUSR2, then the sweep job's SIGTERM: the second signal
    had exited at once (status 143) with no checkpoint, at every requeue (found on a real SLURM)."""
    run = tmp_path / "stopped run"  # (a space: the printed command must still name the folder)
    proc = start(tmp_path, run.name, "--checkpoint-freq", "0")
    for line in proc.stdout:  # somewhere inside the run
        if line.startswith("step      300/1200"):
            break
    proc.send_signal(signal.SIGUSR2)
    proc.send_signal(signal.SIGTERM)  # (as submitit's handler does, while the step and the checkpoint are under way)
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 75 and "stopped by SIGUSR2" in out, out[-2000:]
    (command,) = [line.split("Continue with: ", 1)[1] for line in out.splitlines() if "Continue with: " in line]
    assert shlex.split(command) == ["python", "plad_sac_jax.py", "--resume", str(run)]
    (ckpt,) = glob.glob(str(run / "checkpoints" / "step_*.msgpack"))
    step = int(os.path.basename(ckpt)[5:13])
    assert 0 < step < 1200
    out = resume(run, "--checkpoint-freq", "600")
    assert out.returncode == 0, out.stderr[-2000:]
    assert_same_run(straight, run)


@pytest.mark.slow
def test_truncated_newest_checkpoint_falls_back_to_the_previous_one(tmp_path, straight):
    run = tmp_path / "run"
    shutil.copytree(straight, run)  # a finished run, checkpoints at 600 and 1200
    newest = run / "checkpoints" / "step_00001200.msgpack"
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])
    out = resume(run)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "warning: skipping" in out.stdout and "at step 600" in out.stdout
    assert_same_run(straight, run)


@pytest.mark.slow
def test_a_checkpoint_from_before_the_flops_count_resumes_without_inventing_it(tmp_path, straight):
    """A run checkpointed before charts/train_flops existed resumes as before and logs no training FLOPs
    after the resume (counted from 0 they would be silently wrong)."""
    run = tmp_path / "run"
    shutil.copytree(straight, run)
    (run / "checkpoints" / "step_00001200.msgpack").unlink()  # the resume starts from 600
    older = run / "checkpoints" / "step_00000600.msgpack"
    payload = read_checkpoint(str(older))
    del payload["loop"]["train_flops"]
    older.write_bytes(checkpoint_bytes(payload))
    out = resume(run)
    assert out.returncode == 0, out.stderr[-2000:]
    la, lb = logged(straight), logged(run)
    assert lb["charts/train_flops"] == [(s, v) for s, v in la["charts/train_flops"] if s <= 600]
    assert {t: v for t, v in la.items() if t != "charts/train_flops"} == {t: v for t, v in lb.items() if t != "charts/train_flops"}


def test_resume_refuses_a_changed_flag_and_a_run_without_checkpoint(tmp_path, straight):
    before = sorted(os.listdir(straight))
    out = resume(straight, "--batch-size", "64")
    assert out.returncode != 0 and "--batch-size" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert sorted(os.listdir(straight)) == before
    empty = tmp_path / "empty"
    empty.mkdir()
    out = resume(empty)
    assert out.returncode != 0 and "no complete checkpoint" in out.stderr
    assert os.listdir(empty) == []
    out = subprocess.run([sys.executable, "plad_sac_jax.py", *FLAGS, "--runs-dir", str(straight.parent), "--run-name",
                          "straight"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "--run-name" in out.stderr and "--resume" in out.stderr


DQN_FLAGS = ["--env-id", "BreakoutNoFrameskip-v4", "--prune-method", "plad", "--total-timesteps", "400",
             "--learning-starts", "100", "--buffer-size", "1000", "--batch-size", "8", "--prune-start", "100",
             "--prune-end", "350", "--prune-freq", "50", "--memory-reset-interval", "300", "--collection-after-reset", "50",
             "--target-network-frequency", "100", "--track-wsr-freq", "100", "--probe-batch-size", "8",
             "--log-freq", "50", "--progress-freq", "50", "--checkpoint-freq", "200"]


def dqn_final(run_dir):
    return read_checkpoint(os.path.join(run_dir, "checkpoints", "step_00000400.msgpack"))


@pytest.mark.slow
def test_dm_control_run_killed_after_a_checkpoint_resumes_bit_exact(tmp_path):
    """A DeepMind Control Suite task (Fig. 23's envs) through the whole checkpoint: its state is not gymnasium's
    MuJoCo env's (the task's RNG is a RandomState, the step count is dm_control's own; test_sac checks each
    piece on an env alone); with gymnasium's MuJoCo state alone its checkpoint fails (the env has no `model`)."""
    flags = ["--env-id", "dm_control/cheetah-run-v0", "--prune-method", "magnitude", "--prune-start", "300",
             "--prune-end", "1100", "--prune-freq", "100", "--total-timesteps", "1200",
             "--learning-starts", "200", "--batch-size", "32", "--hidden-dim", "32", "--eval-freq", "600",
             "--eval-episodes", "2", "--log-freq", "100", "--progress-freq", "600", "--checkpoint-freq", "600",
             "--runs-dir", str(tmp_path)]
    straight = subprocess.run([sys.executable, "plad_sac_jax.py", *flags, "--run-name", "straight"], cwd=ROOT,
                              capture_output=True, text=True, timeout=600)
    assert straight.returncode == 0, straight.stderr[-2000:]
    proc = subprocess.Popen([sys.executable, "plad_sac_jax.py", *flags, "--run-name", "killed"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(tmp_path / "killed" / "checkpoints" / "step_00000600.msgpack", proc)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    out = resume(tmp_path / "killed")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "at step 600" in out.stdout
    assert_same_run(tmp_path / "straight", tmp_path / "killed")


def start_dqn(runs, name):
    return subprocess.Popen([sys.executable, "plad_dqn_jax.py", *DQN_FLAGS, "--runs-dir", str(runs), "--run-name", name],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def dqn_straight(tmp_path_factory):
    """A DQN run never stopped, checkpoints at 200 and 400."""
    runs = tmp_path_factory.mktemp("dqn")
    straight = start_dqn(runs, "straight")
    _, err = straight.communicate(timeout=600)
    assert straight.returncode == 0, err[-2000:]
    return runs / "straight"


@pytest.mark.slow
def test_dqn_sigkill_after_a_checkpoint_then_resume_is_bit_exact(tmp_path, dqn_straight):
    """DQN: the frame memory, ALE's state and RNG, the wrappers' frame stack and lives, Python's
    epsilon-greedy RNG, the probe batch and the WSR reference all come back."""
    killed = start_dqn(tmp_path, "killed")
    wait_for(tmp_path / "killed" / "checkpoints" / "step_00000200.msgpack", killed)
    time.sleep(0.5)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    out = subprocess.run([sys.executable, "plad_dqn_jax.py", "--resume", str(tmp_path / "killed")], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "at step 200" in out.stdout
    a, b = dqn_final(dqn_straight), dqn_final(tmp_path / "killed")
    for part in ("state", "masks", "acting_weights"):
        for x, y in zip(jax_leaves(a[part]), jax_leaves(b[part])):
            np.testing.assert_array_equal(x, y)
    assert a["loop"] == b["loop"] and a["loop"]["memory_resets"] == 1
    la, lb = logged(dqn_straight), logged(tmp_path / "killed")
    assert la.keys() == lb.keys() and "plasticity/overlap" in la
    for tag in la:
        assert la[tag] == lb[tag], tag


@pytest.mark.slow
def test_dqn_checkpoint_from_before_the_flops_count_resumes_without_inventing_it(tmp_path, dqn_straight):
    """As for SAC: a DQN run checkpointed before charts/train_flops existed logs no training FLOPs after
    its resume (counted from 0 they would be silently wrong), and every other scalar as before."""
    run = tmp_path / "run"
    shutil.copytree(dqn_straight, run)
    (run / "checkpoints" / "step_00000400.msgpack").unlink()  # the resume starts from 200
    older = run / "checkpoints" / "step_00000200.msgpack"
    payload = read_checkpoint(str(older))  # (the plumbing is the same text in both scripts)
    del payload["loop"]["train_flops"]
    older.write_bytes(checkpoint_bytes(payload))
    out = subprocess.run([sys.executable, "plad_dqn_jax.py", "--resume", str(run)], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    la, lb = logged(dqn_straight), logged(run)
    assert any(s > 200 for s, _ in la["charts/train_flops"])
    assert lb["charts/train_flops"] == [(s, v) for s, v in la["charts/train_flops"] if s <= 200]
    assert {t: v for t, v in la.items() if t != "charts/train_flops"} == {t: v for t, v in lb.items() if t != "charts/train_flops"}


@pytest.mark.slow
def test_nonfinite_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    """A learning rate of 1e30 blows the critics up within the first gradient steps: the run stops
    at the next log with one line naming the step and the loss, status 3; the checkpoint from
    before (step 200) is untouched and no later one is written."""
    import plad_sac_jax as sac
    args = sac.Args(env_id="Hopper-v4", total_timesteps=1000, learning_starts=200, q_lr=1e30, policy_lr=1e30,
                    batch_size=32, hidden_dim=16, eval_freq=0, log_freq=100, progress_freq=1000, track_wsr_freq=0,
                    checkpoint_freq=200, runs_dir=str(tmp_path), run_name="nan")
    with pytest.raises(SystemExit) as exc:
        sac.main(args)
    assert exc.value.code == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: step 300: ") and "not finite" in err[0]
    ckpts = sorted(os.listdir(tmp_path / "nan" / "checkpoints"))
    assert ckpts == ["buffer", "step_00000200.msgpack"]
    ckpt = read_checkpoint(tmp_path / "nan" / "checkpoints" / "step_00000200.msgpack")
    assert all(np.isfinite(x).all() for x in jax_leaves(ckpt["state"]))


def test_default_run_names_never_clash(tmp_path, monkeypatch):
    """Two runs of the same env, method and seed started in the same second get two folders, and
    the name says the method and sparsity."""
    import plad_sac_jax as sac
    monkeypatch.setattr(time, "time", lambda: 1797000000.0)
    args = sac.resolve_args(sac.Args(env_id="HalfCheetah-v4", runs_dir=str(tmp_path)))
    first, second = make_run_dir(args, sac.SCRIPT.run_label), make_run_dir(args, sac.SCRIPT.run_label)
    assert os.path.basename(first) == "HalfCheetah-v4__plad_sac_jax__plad0.9__1__1797000000"
    assert second == first + "-2"
    # a Control Suite id's "/" would have made two folders, the run one level below the others (sweep and
    # report read {runs}/*/)
    dmc = make_run_dir(sac.resolve_args(sac.Args(env_id="dm_control/cheetah-run-v0", runs_dir=str(tmp_path))), sac.SCRIPT.run_label)
    assert os.path.dirname(dmc) == str(tmp_path)
    assert os.path.basename(dmc) == "dm_control-cheetah-run-v0__plad_sac_jax__plad0.9__1__1797000000"
