"""The run plumbing both training scripts import (plad_utils: run folder, checkpoints, resume, signals), run
as each script uses it. Bugs caught: a damaged newest checkpoint that stops a resume instead
of falling back; another script's checkpoint taken as this one's; a plumbing that reads a global of one
script (it was one text copied into both, reading ALGORITHM, ROWS_DIR, Args of whichever file held it)."""

import os

import numpy as np
import pytest

import plad_dqn_jax as dqn
import plad_sac_jax as sac
import plad_utils.run
from plad_utils.checkpoints import checkpoint_bytes, newest_complete_checkpoint, read_checkpoint
from plad_utils.events import SummaryWriter
from plad_utils.run import Run, release_lock
from plad_utils.safe_files import save_atomic

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def write_checkpoint(script, path, step, files=(), **extra):
    payload = {"format_version": script.SCRIPT.checkpoint_format, "algorithm": script.SCRIPT.algorithm, "step": step,
               "buffer": {"files": list(files)}, "params": np.arange(1000, dtype=np.float32), **extra}
    path.write_bytes(checkpoint_bytes(payload))


def flip(path, at):
    data = bytearray(path.read_bytes())
    data[at:at + 64] = bytes(255 - x for x in data[at:at + 64])
    path.write_bytes(bytes(data))


DAMAGE = {  # what happens to the newest checkpoint (step 200) or to the buffer file only it lists
    "truncated checkpoint": lambda ckpts, rows: (ckpts / "step_00000200.msgpack").write_bytes(
        (ckpts / "step_00000200.msgpack").read_bytes()[:500]),
    "flipped bytes in the checkpoint": lambda ckpts, rows: flip(ckpts / "step_00000200.msgpack", 2000),
    "buffer file missing": lambda ckpts, rows: os.remove(rows),
    "buffer file truncated": lambda ckpts, rows: rows.write_bytes(rows.read_bytes()[:300]),
    "flipped bytes in the buffer file": lambda ckpts, rows: flip(rows, 1000),
}


@pytest.mark.parametrize("damage", DAMAGE)
@pytest.mark.parametrize("script", [sac, dqn], ids=["sac", "dqn"])
def test_a_damaged_newest_checkpoint_falls_back_to_the_previous_one(tmp_path, script, damage, capsys):
    """Before checksums a checkpoint with flipped bytes loaded (and the run took NaN actions), and a
    truncated buffer file ended the resume in zipfile's traceback."""
    ckpts = tmp_path / "checkpoints"
    (ckpts / script.SCRIPT.rows_dir).mkdir(parents=True)
    names = ["rows_000000000000_000000000500.npz", "rows_000000000500_000000001000.npz"]
    for name in names:
        np.savez(ckpts / script.SCRIPT.rows_dir / name, obs=np.ones((500, 11), np.float32))
    write_checkpoint(script, ckpts / "step_00000100.msgpack", 100, files=names[:1])
    write_checkpoint(script, ckpts / "step_00000200.msgpack", 200, files=names)
    assert newest_complete_checkpoint(str(tmp_path), script.SCRIPT)[1]["step"] == 200
    DAMAGE[damage](ckpts, ckpts / script.SCRIPT.rows_dir / names[1])
    path, ckpt = newest_complete_checkpoint(str(tmp_path), script.SCRIPT)
    assert path.endswith("step_00000100.msgpack") and ckpt["step"] == 100
    np.testing.assert_array_equal(ckpt["params"], np.arange(1000, dtype=np.float32))
    out = capsys.readouterr().out
    assert "warning: skipping checkpoint" in out and "step_00000200.msgpack" in out


@pytest.mark.parametrize("script, other", [(sac, dqn), (dqn, sac)], ids=["sac", "dqn"])
def test_another_scripts_checkpoint_is_refused_in_one_line(tmp_path, script, other):
    (tmp_path / "checkpoints").mkdir()
    write_checkpoint(other, tmp_path / "checkpoints" / "step_00000100.msgpack", 100)
    with pytest.raises(SystemExit) as exc:
        newest_complete_checkpoint(str(tmp_path), script.SCRIPT)
    message = str(exc.value)
    assert message.startswith("error: --resume") and repr(other.SCRIPT.algorithm) in message and "\n" not in message


@pytest.mark.parametrize("script", [sac, dqn], ids=["sac", "dqn"])
def test_a_failed_atomic_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, script):
    path = tmp_path / "args.json"
    path.write_bytes(b"old")

    def broken(f):
        f.write(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        save_atomic(str(path), broken)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["args.json"]


@pytest.mark.parametrize("script", [sac, dqn], ids=["sac", "dqn"])
def test_a_resume_removes_the_temporary_files_a_killed_run_left(tmp_path, script):
    """A second stop signal exits at once, inside save_atomic perhaps: its .tmp files were never cleaned."""
    ckpts = tmp_path / "run" / "checkpoints"
    (ckpts / script.SCRIPT.rows_dir).mkdir(parents=True)
    write_checkpoint(script, ckpts / "step_00000100.msgpack", 100)
    (ckpts / "step_00000200.msgpack.tmp").write_bytes(b"half")
    (ckpts / script.SCRIPT.rows_dir / "rows_000000000000_000000000200.npz.tmp").write_bytes(b"half")
    args = script.resolve_args(script.Args(total_timesteps=1000, learning_starts=100, buffer_size=1000,
                                           **({"env_id": "Hopper-v4", "prune_method": "dense"} if script is sac else {})))
    resumed = {**read_checkpoint(str(ckpts / "step_00000100.msgpack")), "path": str(ckpts / "step_00000100.msgpack")}
    run = Run(script.SCRIPT, args, resumed)
    run.writer.close()
    release_lock(run.lock)
    assert sorted(os.listdir(ckpts)) == [script.SCRIPT.rows_dir, "step_00000100.msgpack"]
    assert os.listdir(ckpts / script.SCRIPT.rows_dir) == []


@pytest.mark.parametrize("script", [sac, dqn], ids=["sac", "dqn"])
def test_a_full_disk_under_the_event_writer_is_one_line(tmp_path, script, monkeypatch):
    """tensorboard's and tensorboardX's writers write from a thread: a full disk gave that thread's
    traceback (and with tensorboardX's bounded queue, a run that hung)."""
    writer = SummaryWriter(str(tmp_path))

    def full(data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(writer._records, "write", full)
    with pytest.raises(SystemExit) as exc:
        writer.add_scalar("charts/SPS", 1.0, 1)
    assert str(exc.value).startswith("error: the event file ") and "No space left" in str(exc.value)


@pytest.mark.parametrize("script", [sac, dqn], ids=["sac", "dqn"])
def test_a_checkpoint_the_disk_refuses_says_whether_an_earlier_one_exists(tmp_path, script, monkeypatch):
    args = script.resolve_args(script.Args(total_timesteps=1000, learning_starts=100, buffer_size=1000,
                                           runs_dir=str(tmp_path), run_name="r",
                                           **({"env_id": "Hopper-v4", "prune_method": "dense"} if script is sac else {})))
    run = Run(script.SCRIPT, args, None)

    class Empty:
        capacity, COUNTERS, rng = 10, (), np.random.default_rng(0)

        def live_rows(self):
            return 0, 0

    def full(path, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plad_utils.run, "save_atomic", full)
    with pytest.raises(SystemExit) as exc:
        run.checkpoint(100, {"buffer": {}}, Empty(), finite=())
    assert str(exc.value).endswith("no earlier checkpoint exists")
    write_checkpoint(script, tmp_path / "r" / "checkpoints" / "step_00000050.msgpack", 50)
    with pytest.raises(SystemExit) as exc:
        run.checkpoint(100, {"buffer": {}}, Empty(), finite=())
    assert str(exc.value).endswith("the previous checkpoint is intact")
    run.writer.close()
    release_lock(run.lock)


@pytest.mark.parametrize("script", [sac, dqn], ids=["sac", "dqn"])
def test_eval_model_refuses_the_flags_it_would_ignore(tmp_path, script, monkeypatch):
    """--eval-model takes every setting from the model's run: `--eval-model M --env-id X --seed 3` evaluated
    on the run's env and seeds and said nothing of X or 3. Refused in one line, before the model is read."""
    import dataclasses
    monkeypatch.setattr(script, "evaluate_saved_model", lambda args: pytest.fail("the model was read"))
    args = dataclasses.replace(script.Args(), eval_model=str(tmp_path / "m.cleanrl_model"), seed=3)
    with pytest.raises(SystemExit, match=r"--eval-model takes the settings of the model's run .*; drop --env-id, --seed "
                                         r"\(allowed with it: --eval-episodes, --capture-video"):
        script.main(args, named={"eval_model", "env_id", "seed", "eval_episodes"})


@pytest.mark.parametrize("script", [sac, dqn], ids=["sac", "dqn"])
def test_wandb_flags_without_track_are_refused(tmp_path, script):
    """`--wandb-project-name P` without --track trained and logged nothing to W&B, silently."""
    import dataclasses
    for flags, message in ((dict(wandb_project_name="p"), "--wandb-project-name names the W&B project of --track"),
                           (dict(wandb_entity="e", wandb_project_name="p"),
                            "--wandb-project-name, --wandb-entity name the W&B project of --track")):
        with pytest.raises(SystemExit, match=message + "; add --track"):
            script.main(dataclasses.replace(script.Args(), runs_dir=str(tmp_path / "runs"), **flags))
    assert not (tmp_path / "runs").exists()
