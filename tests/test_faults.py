"""Bad input and damaged runs, typed as a user types them: one line naming the flag or file, a
non-zero exit, nothing written. Each case below was accepted silently or ended in a traceback
before: a run name that escaped --runs-dir, a resume that ignored a flag given at its
default value, a resume to a total below the checkpoint's step, a refill smaller than a batch."""

import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import plad_dqn_jax as dqn
import plad_sac_jax as sac
import plad_utils.run
from plad_utils.checkpoints import checkpoint_bytes, newest_complete_checkpoint, read_checkpoint
from plad_utils.events import Clock
from plad_utils.flags import flags_given, resume_args
from plad_utils.safe_files import save_atomic
import sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = {"sac": ("plad_sac_jax.py", sac, ["--env-id", "Hopper-v4", "--prune-method", "dense", "--total-timesteps", "1500",
                                            "--learning-starts", "200"]),
           "dqn": ("plad_dqn_jax.py", dqn, ["--total-timesteps", "1500", "--learning-starts", "200", "--buffer-size", "2000"])}


def run(script, *argv):
    return subprocess.run([sys.executable, script, *argv], cwd=ROOT, capture_output=True, text=True, timeout=300)


def assert_one_line_error(out, *words):
    lines = out.stderr.strip().splitlines()
    assert out.returncode != 0 and len(lines) == 1 and lines[0].startswith("error: "), out.stderr[-2000:]
    for word in words:
        assert word in lines[0], lines[0]


@pytest.mark.parametrize("flag", ["--run-name", "--exp-name"])
@pytest.mark.parametrize("which", SCRIPTS)
def test_a_run_name_is_one_folder_inside_runs_dir(tmp_path, which, flag):
    script, _, base = SCRIPTS[which]
    runs = tmp_path / "deep" / "runs"
    out = run(script, *base, "--runs-dir", str(runs), flag, "../../escape")
    assert_one_line_error(out, flag)
    assert not (tmp_path / "deep").exists() and not (tmp_path / "escape").exists()


def fake_run(tmp_path, module, step: int, **args) -> str:
    """A run folder whose one checkpoint (at `step`) holds `args`, resolved as the script resolves them."""
    stored = dataclasses.asdict(module.resolve_args(module.Args(**args)))
    ckpt_dir = tmp_path / "run" / "checkpoints"
    ckpt_dir.mkdir(parents=True)
    payload = {"format_version": module.SCRIPT.checkpoint_format, "algorithm": module.SCRIPT.algorithm, "step": step,
               "args": json.dumps(stored), "buffer": {"files": []}}
    (ckpt_dir / f"step_{step:08d}.msgpack").write_bytes(checkpoint_bytes(payload))
    return str(tmp_path / "run")


@pytest.mark.parametrize("given, flag", [
    (["--prune-method", "plad"], "--prune-method"),  # plad is the default method: it used to be ignored
    (["--learning-starts", "10000"], "--learning-starts"),  # the default value, the run's is 200
    (["--run-name", "other"], "--run-name"),
    (["--runs-dir", "elsewhere"], "--runs-dir"),
])
def test_resume_refuses_a_given_flag_that_differs_from_the_run_even_at_its_default(tmp_path, given, flag):
    run_dir = fake_run(tmp_path, sac, 1000, env_id="Hopper-v4", prune_method="dense", total_timesteps=1500,
                       learning_starts=200)
    out = run("plad_sac_jax.py", "--resume", run_dir, *given)
    assert_one_line_error(out, flag)
    assert os.listdir(run_dir) == ["checkpoints"]


@pytest.mark.parametrize("which", SCRIPTS)
def test_resume_refuses_a_total_below_the_checkpoints_step(tmp_path, which):
    script, module, _ = SCRIPTS[which]
    extra = dict(env_id="Hopper-v4", prune_method="dense") if which == "sac" else dict(buffer_size=2000)
    run_dir = fake_run(tmp_path, module, 1000, total_timesteps=1500, learning_starts=200, **extra)
    out = run(script, "--resume", run_dir, "--total-timesteps", "700")
    assert_one_line_error(out, "--total-timesteps 700", "1000")


def test_resume_accepts_the_runs_own_values_and_resumable_flags():
    """The refusals above must not refuse what a resume may say: the run's own values, and
    --total-timesteps and the logging flags (what sweep.py passes)."""
    stored = dataclasses.asdict(sac.resolve_args(sac.Args(env_id="Hopper-v4", prune_method="dense", total_timesteps=1500,
                                                          learning_starts=200)))
    given = sac.Args(resume="r", prune_method="dense", total_timesteps=3000, log_freq=50)
    merged = resume_args(sac.SCRIPT, given, stored, named={"resume", "prune_method", "total_timesteps", "log_freq"})
    assert (merged.prune_method, merged.total_timesteps, merged.log_freq, merged.learning_starts) == ("dense", 3000, 50, 200)


@pytest.mark.parametrize("which, method", [("sac", "set"), ("dqn", "plad")])
def test_a_run_stored_at_target_sparsity_0_still_resumes(which, method):
    """The refusal of --target-sparsity 0 with a sparse method must not strand a run started before it
    (as the other refusals of flags that change nothing, a resumed run's stored value is its own)."""
    module = SCRIPTS[which][1]
    with pytest.raises(SystemExit, match="--target-sparsity 0"):
        module.resolve_args(module.Args(prune_method=method, target_sparsity=0.0))
    assert module.resolve_args(module.Args(prune_method=method, target_sparsity=0.0, resume="run")).target_sparsity == 0.0


def test_flags_given_tells_a_flag_at_its_default_from_one_not_given():
    assert flags_given(["--prune-method", "plad", "--no-dwr", "--seed=3", "--resume", "r"], sac.Args) == \
        {"prune_method", "dwr", "seed", "resume"}


@pytest.mark.parametrize("overrides", [dict(collection_after_reset=100, batch_size=256),
                                       dict(collection_after_reset=2, batch_size=1, memory_reset=True,
                                            prune_method="rlx2", nstep=3)])
def test_a_refill_smaller_than_a_batch_is_refused(overrides):
    """After a reset updates resume once the buffer holds --collection-after-reset transitions: with
    fewer than a batch, every batch resamples a handful of them (and n-step sampling fails below n)."""
    args = sac.Args(**{"env_id": "Hopper-v4", "total_timesteps": 100_000, "plad_reading": "text", **overrides})
    with pytest.raises(SystemExit) as exc:
        sac.resolve_args(args)
    assert "--collection-after-reset" in str(exc.value) and "\n" not in str(exc.value)


# --- The third round: no code runs from a file a run reads, no foreign file adopted, one writer per folder,
# nothing lost to a full disk at the end. Each test failed on the code before these fixes.
TINY_SAC = ["--env-id", "Hopper-v4", "--prune-method", "dense", "--total-timesteps", "600", "--learning-starts", "200",
            "--batch-size", "32", "--hidden-dim", "16", "--buffer-size", "1000", "--eval-freq", "0", "--progress-freq",
            "300", "--checkpoint-freq", "300", "--save-model"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A finished SAC run with checkpoints at 300 and 600 and a saved model (made once; tests copy it)."""
    runs = tmp_path_factory.mktemp("tiny")
    out = run("plad_sac_jax.py", *TINY_SAC, "--runs-dir", str(runs), "--run-name", "r")
    assert out.returncode == 0, out.stderr[-2000:]
    last = out.stdout.strip().splitlines()[-1]  # (a run ended without a word on its end)
    assert last.startswith(f"finished: {runs / 'r'}  600 steps  no evaluation  wall time "), last  # (... since it started or resumed)
    return runs / "r"


def copy_of(run_dir, tmp_path, name="r"):
    import shutil
    shutil.copytree(run_dir, tmp_path / name)
    os.remove(tmp_path / name / "done.json")
    return tmp_path / name


class Marker:
    """Unpickled, it creates a file: the proof that a file's pickle ran."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_a_pickle_in_a_dqn_checkpoint_never_runs(tmp_path):
    """The DQN checkpoint kept the ALE and wrapper state as a pickle: a step file rewritten with a pickled
    object (and its CRC recomputed) ran the object's code on --resume. Now that state is plain data; a
    checkpoint of the old format is refused in one line, unread, and the probe reads it without unpickling."""
    import pickle
    marker = tmp_path / "marker"
    stored = dataclasses.asdict(dqn.resolve_args(dqn.Args(total_timesteps=1500, learning_starts=200, buffer_size=2000)))
    ckpts = tmp_path / "run" / "checkpoints"
    ckpts.mkdir(parents=True)
    for version in (3, 4):  # the old format's field, and the new one's field holding the pickle
        payload = {"format_version": version, "algorithm": "dqn", "step": 1000, "args": json.dumps(stored),
                   "buffer": {"files": []}, "host_state": pickle.dumps(Marker(marker)),
                   "env": {"ale": pickle.dumps(Marker(marker))}}
        (ckpts / "step_00001000.msgpack").write_bytes(checkpoint_bytes(payload))
        out = run("plad_dqn_jax.py", "--resume", str(tmp_path / "run"))  # (ALE prints its banner on stderr first)
        assert out.returncode != 0 and "Traceback" not in out.stderr, out.stderr[-3000:]
        assert out.stderr.strip().splitlines()[-1].startswith("error: --resume: checkpoint"), out.stderr[-3000:]
        assert not marker.exists()
    out = subprocess.run([sys.executable, "wsr_probe.py", "curves", str(tmp_path / "run"), "--out", str(tmp_path / "o")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert not marker.exists(), out.stderr[-2000:]


def test_a_pickle_in_a_buffer_file_or_a_model_never_runs(tmp_path, tiny_run):
    """A buffer file holding an object array (which np.load would unpickle) ended --resume and wsr_probe.py in a
    traceback; --eval-model on a pickle must not run it either. Each is one line, and no code of the file runs."""
    import glob
    marker = tmp_path / "marker"
    r = copy_of(tiny_run, tmp_path)
    rows = sorted(glob.glob(str(r / "checkpoints" / "buffer" / "*.npz")))[-1]
    np.savez(rows, obs=np.array([Marker(marker)], dtype=object))
    out = run("plad_sac_jax.py", "--resume", str(r))
    assert_one_line_error(out, "buffer file", "cannot be")
    out = subprocess.run([sys.executable, "wsr_probe.py", "curves", str(r), "--out", str(tmp_path / "o")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode != 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    import pickle
    (r / "plad_sac_jax.cleanrl_model").write_bytes(pickle.dumps(Marker(marker)))
    out = run("plad_sac_jax.py", "--eval-model", str(r / "plad_sac_jax.cleanrl_model"))
    assert_one_line_error(out, "--eval-model")
    out = subprocess.run([sys.executable, "report.py", str(tmp_path), "--out", str(tmp_path / "rep"), "--no-plots"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert "Traceback" not in out.stderr, out.stderr[-2000:]
    assert not marker.exists()


def test_a_checkpoint_of_another_run_is_refused(tmp_path, tiny_run):
    """A step file (or buffer file) of another run copied into a run folder was resumed without a word, and
    rewrote that folder's args.json. Every checkpoint and buffer file names the run it belongs to."""
    r = copy_of(tiny_run, tmp_path)
    args_json = (r / "args.json").read_bytes()
    (r / "run_id").write_text("0" * 32)  # the folder of another run, holding this run's checkpoints
    out = run("plad_sac_jax.py", "--resume", str(r))
    assert_one_line_error(out, "checkpoint of another run")
    assert (r / "args.json").read_bytes() == args_json


def test_a_second_writer_of_a_run_folder_is_refused_and_a_killed_one_is_not(tmp_path, tiny_run):
    """Two --resume of one folder both trained to the end, writing the same files; a sweep's orphaned worker
    and the rerun's resume did the same. The folder's lock is held by a live process only."""
    r = copy_of(tiny_run, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", "from plad_utils.run import hold_lock; import sys, time; hold_lock(sys.argv[1]); "
                               "print('held', flush=True); time.sleep(120)", str(r)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    out = run("plad_sac_jax.py", "--resume", str(r))
    assert_one_line_error(out, "is being written by pid", str(holder.pid))
    holder.kill()  # (SIGKILL: the kernel drops its lock)
    holder.wait()
    out = run("plad_sac_jax.py", "--resume", str(r))
    assert out.returncode == 0, out.stderr[-2000:]
    assert (r / "done.json").exists()


def test_a_full_disk_at_the_end_keeps_the_run_and_a_resume_writes_the_model(tmp_path, monkeypatch, capsys):
    """save_atomic's OSError (disk full) escaped finish(): no model, no done.json, a traceback. Now one line; the
    checkpoint at the last step (written with --save-model) is intact, and --resume writes the model."""
    import tyro
    args = tyro.cli(sac.Args, args=TINY_SAC + ["--runs-dir", str(tmp_path), "--run-name", "full"])
    real = save_atomic

    def full_at_the_model(path, data):
        if path.endswith(".cleanrl_model"):
            raise OSError(28, "No space left on device")
        return real(path, data)

    monkeypatch.setattr(plad_utils.run, "save_atomic", full_at_the_model)
    with pytest.raises(SystemExit) as exc:
        sac.main(args)
    message = str(exc.value)
    assert message.startswith("error: the end of the run could not be written") and "step_00000600.msgpack" in message
    assert "\n" not in message and not (tmp_path / "full" / "done.json").exists()
    monkeypatch.setattr(plad_utils.run, "save_atomic", real)
    sac.main(sac.Args(resume=str(tmp_path / "full")), named={"resume"})
    assert (tmp_path / "full" / "plad_sac_jax.cleanrl_model").exists() and (tmp_path / "full" / "done.json").exists()


@pytest.mark.parametrize("overrides, words", [
    (dict(run_name="r" * 300), ["--run-name is 300 bytes long"]),  # was "--runs-dir 'runs' is not a writable folder"
    (dict(run_name="two\nlines"), ["--run-name", "no newline"]),  # was accepted
    (dict(prune_method="dense", total_timesteps=1), ["--learning-starts (10000) must be below"]),  # spoke of --prune-start
    (dict(hidden_dim=200_000), ["do not fit in memory", "--hidden-dim"]),  # RESOURCE_EXHAUSTED after args.json
])
def test_messages_name_the_real_cause_and_nothing_is_written(tmp_path, overrides, words):
    runs = tmp_path / "runs"
    base = dict(env_id="Hopper-v4", runs_dir=str(runs), total_timesteps=2000, learning_starts=500, collection_after_reset=300)
    if overrides.get("prune_method") == "dense":  # (its own defaults: the case is dense's learning start)
        base = dict(env_id="Hopper-v4", runs_dir=str(runs))
    args = dataclasses.replace(sac.Args(), **{**base, **overrides})
    with pytest.raises(SystemExit) as exc:
        sac.main(args)
    message = str(exc.value)
    assert message.startswith("error: ") and "\n" not in message.strip(), message
    for word in words:
        assert word in message, message
    assert not runs.exists() or not os.listdir(runs)


def test_a_target_the_network_cannot_reach_is_warned_of(tmp_path, capsys):
    """Each kernel keeps at least one weight: at --hidden-dim 1 a 0.999999 target ended at 0.72, silently."""
    args = dataclasses.replace(sac.Args(), env_id="Hopper-v4", runs_dir=str(tmp_path), total_timesteps=400,
                               learning_starts=300, collection_after_reset=300, batch_size=32, eval_freq=0,
                               hidden_dim=1, target_sparsity=0.999999)
    sac.main(args)
    assert "warning: --target-sparsity 0.999999: the actor can reach 0.7222 at most" in capsys.readouterr().out


def test_the_dqn_eval_model_of_a_sac_model_says_so(tmp_path, tiny_run):
    """It said "Disable frame-skipping in the original env" (the SAC run's Hopper through Atari's wrappers)."""
    out = run("plad_dqn_jax.py", "--eval-model", str(tiny_run / "plad_sac_jax.cleanrl_model"))
    lines = out.stderr.strip().splitlines()
    assert out.returncode != 0 and lines[-1].startswith("error: --eval-model") and "flags this script does not know" in lines[-1]


def test_a_mujoco_gl_that_does_not_load_is_one_line(tmp_path):
    """MUJOCO_GL=bogus ended in gym_make's RuntimeError traceback, even without --capture-video."""
    out = subprocess.run([sys.executable, "plad_sac_jax.py", *SCRIPTS["sac"][2], "--runs-dir", str(tmp_path / "runs")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "bogus"})
    assert out.returncode != 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert out.stderr.strip().splitlines()[-1].startswith("error: --env-id Hopper-v4: the env cannot be made")
    assert not (tmp_path / "runs").exists()


def test_a_checkpoint_that_cannot_be_opened_is_refused_not_skipped(tmp_path):
    """An unreadable newest checkpoint was called "truncated or corrupt" and skipped, so that a later checkpoint
    would overwrite an intact file. (As root no permission stops a read: a folder in its place stands for any
    file that open() refuses.)"""
    (tmp_path / "checkpoints" / "step_00000200.msgpack").mkdir(parents=True)
    with pytest.raises(SystemExit) as exc:
        newest_complete_checkpoint(str(tmp_path), sac.SCRIPT)
    assert "cannot be opened" in str(exc.value) and "left as it is" in str(exc.value)


def test_report_lists_a_run_whose_events_cannot_be_read(tmp_path, monkeypatch):
    """report.py on an unreadable events file ended in a PermissionError traceback."""
    from plad_utils import report_runs
    run_dir = tmp_path / "r"
    run_dir.mkdir()
    (run_dir / "args.json").write_text(json.dumps(dataclasses.asdict(sac.resolve_args(sac.Args(
        env_id="Hopper-v4", prune_method="dense", total_timesteps=3000, learning_starts=500)))))

    def unreadable(path):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(report_runs, "read_scalars", unreadable)
    unread = []
    assert report_runs.load_runs((str(tmp_path),), unread) == [] and "its events cannot be read (Permission denied)" in unread[0][1]


def test_a_renderer_that_fails_half_made_is_one_line(tmp_path):
    """MUJOCO_GL=glx --capture-video gave the right line after a 9-line "Exception ignored" traceback (the
    half-made renderer's __del__)."""
    out = subprocess.run([sys.executable, "plad_sac_jax.py", *SCRIPTS["sac"][2], "--capture-video", "--eval-freq", "500",
                          "--runs-dir", str(tmp_path / "runs")], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MUJOCO_GL": "glx"})
    assert_one_line_error(out, "--capture-video", "MUJOCO_GL=glx")
    assert not (tmp_path / "runs").exists()


def test_buffer_rows_of_another_run_or_another_shape_are_refused(tmp_path, tiny_run):
    """Foreign buffer rows (another run of the same env) were accepted, and the resumed run then differed from the
    uninterrupted one; rows of another env gave a shape-mismatch traceback."""
    import glob
    for case in ("another run", "another shape"):
        r = copy_of(tiny_run, tmp_path, name=case.replace(" ", "_"))
        rows = sorted(glob.glob(str(r / "checkpoints" / "buffer" / "*.npz")))[-1]
        saved = dict(np.load(rows))
        if case == "another run":
            saved["run_id"] = np.str_("f" * 32)
        else:
            saved["obs"] = np.zeros((len(saved["obs"]), 27), np.float32)  # (Ant's observations in a Hopper run)
        np.savez(rows, **saved)
        out = run("plad_sac_jax.py", "--resume", str(r))
        assert_one_line_error(out, "buffer file", "belongs to run" if case == "another run" else "cannot be used")


# --- Faults, fourth round: nothing outside a run folder is written or deleted through a link ------------------


def test_a_linked_writer_lock_never_overwrites_its_target(tmp_path, tiny_run):
    """--resume of a folder whose writer.lock is a link truncated and overwrote the link's target (hold_lock
    opened it with O_CREAT, following links): a run folder from an archive could overwrite any file. Now one
    line naming the link; the target is untouched. A writer.lock that is a folder is named too (it was "the run
    folder cannot be written")."""
    marker = tmp_path / "marker"
    marker.write_text("the user's file")
    r = copy_of(tiny_run, tmp_path)
    (r / "writer.lock").unlink()
    os.symlink(marker, r / "writer.lock")
    out = run("plad_sac_jax.py", "--resume", str(r))
    assert_one_line_error(out, "writer.lock is a symbolic link")
    assert marker.read_text() == "the user's file"
    (r / "writer.lock").unlink()
    (r / "writer.lock").mkdir()
    assert_one_line_error(run("plad_sac_jax.py", "--resume", str(r)), "writer.lock is a folder")


def test_a_linked_folder_inside_checkpoints_loses_no_file_outside(tmp_path, tiny_run):
    """--resume removed every *.tmp under checkpoints/ with a recursive glob that followed links: a linked folder
    there had the files outside the run removed. Now a link inside a run folder is refused in one line before
    anything is touched, and the clean-up follows no link either."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "work.tmp").write_text("the user's file")
    r = copy_of(tiny_run, tmp_path)
    os.symlink(outside, r / "checkpoints" / "elsewhere")
    assert_one_line_error(run("plad_sac_jax.py", "--resume", str(r)), "checkpoints/elsewhere is a symbolic link")
    assert (outside / "work.tmp").read_text() == "the user's file"
    from plad_utils import safe_files
    safe_files.remove_leftover_tmp(str(r / "checkpoints"))  # (the clean-up itself, should a link get past the check)
    assert (outside / "work.tmp").exists()


def test_a_path_in_a_checkpoints_buffer_list_is_refused(tmp_path, tiny_run):
    """A crafted checkpoint's buffer file names became paths joined to the run folder: "../../x.npz" was read
    from outside it. Only rows_{first}_{last}.npz names are accepted; anything else is one line."""
    import glob
    r = copy_of(tiny_run, tmp_path)
    newest = sorted(glob.glob(str(r / "checkpoints" / "step_*.msgpack")))[-1]
    payload = read_checkpoint(newest)
    payload["buffer"]["files"] = ["../../../outside.npz"]
    with open(newest, "wb") as f:
        f.write(checkpoint_bytes(payload))
    assert_one_line_error(run("plad_sac_jax.py", "--resume", str(r)), "lists a buffer file '../../../outside.npz'")


def test_sweep_and_report_never_write_through_a_link(tmp_path):
    """A sweep folder's log or run folder that is a link, and a planted *.tmp link beside a report file: the log
    was appended to through the link, and save_atomic opened its temporary file through a link left at its name.
    Now the sweep refuses in one line before it starts, and save_atomic removes a planted link, never its target."""
    from plad_utils import safe_files
    import sweep
    marker = tmp_path / "marker"
    marker.write_text("the user's file")
    sweep_dir = tmp_path / "s"
    (sweep_dir / "logs").mkdir(parents=True)
    argv = ["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", "1", "--total-timesteps", "1500",
            "--sweep-dir", str(sweep_dir), "--", "--learning-starts", "200"]
    os.symlink(marker, sweep_dir / "logs" / "Hopper-v4__dense__s1__x767e29.log")
    with pytest.raises(SystemExit, match="Hopper-v4__dense__s1__x767e29.log is a symbolic link"):
        sweep.main(argv)
    assert marker.read_text() == "the user's file" and not (sweep_dir / "runs").exists()
    os.symlink(marker, tmp_path / "report.md.tmp")
    safe_files.save_atomic(str(tmp_path / "report.md"), "the report")
    assert marker.read_text() == "the user's file" and (tmp_path / "report.md").read_text() == "the report"
    os.symlink(marker, tmp_path / "linked.md")
    with pytest.raises(safe_files.LinkRefused):
        safe_files.save_atomic(str(tmp_path / "linked.md"), "x")
    assert marker.read_text() == "the user's file"


def test_flags_after_the_double_dash_count_in_any_spelling():
    """sweep.py ... -- --keep-checkpoints=0 printed a command with the sweep's own --keep-checkpoints 2 after the
    user's, which won (tyro takes the last); the same for --checkpoint-freq=100. --flag=value and --flag_name are
    read as --flag-name value wherever the sweep reads what follows --."""
    import sweep
    args = sweep.Args(grid="custom", envs=("Hopper-v4",), methods=("dense",), seeds=(1,), total_timesteps=1500)
    for extra, kept in ((["--keep-checkpoints=0"], ["--keep-checkpoints", "0"]),
                        (["--checkpoint_freq=100"], ["--checkpoint-freq", "100"])):
        _, cmd = sweep.plan(sweep.expand(args, extra)[0], "/nonexistent", args)
        flags = [a for a in cmd if a.startswith("--")]
        assert " ".join(kept) in " ".join(cmd) and len(set(flags)) == len(flags), cmd  # (each flag once: the user's)
    with pytest.raises(SystemExit, match="--seed=3 after -- would override"):  # (as the user spelled it)
        sweep.expand(args, ["--seed=3"])


@pytest.mark.parametrize("overrides", [dict(memory_reset_interval=100_000, total_timesteps=600, learning_starts=100),
                                       dict(prune_method="dense", memory_reset=True, dwr=True, total_timesteps=3000,
                                            learning_starts=500)])
def test_a_memory_reset_that_never_happens_is_warned_of(capsys, overrides):
    """A reset interval at or beyond the run's length (given, or the text reading's 20000 for dense with
    --memory-reset) was accepted without a word, as an --eval-freq beyond the run is not."""
    sac.resolve_args(sac.Args(env_id="Hopper-v4", **overrides))
    assert "is not below --total-timesteps" in capsys.readouterr().out  # "...: no memory reset ever happens"
    dqn.resolve_args(dqn.Args(memory_reset=True, memory_reset_interval=2000, total_timesteps=1500, learning_starts=200,
                              buffer_size=2000, prune_method="plad", collection_after_reset=100))
    assert "--memory-reset-interval 2000 is not below --total-timesteps 1500" in capsys.readouterr().out


def test_the_eta_is_the_learning_phases_and_said_as_such_before_it(monkeypatch):
    """The ETA extrapolated the session's rate, random-action phase included: 10x off (step 10000/20000 "ETA
    0m25s", then 6 minutes). Here 10000 random steps in 10 s, then 5000 learning steps in 100 s: 85000 steps left
    at 50 per second are 28m20s (the old rate, 15000 in 110 s, said 10m23s)."""
    now = [0.0]
    monkeypatch.setattr(time, "monotonic", lambda: now[0])
    clock = Clock(0, 100_000, learning_starts=10_000)
    now[0] = 5.0
    assert clock.progress(5000).endswith("ETA after learning starts")
    now[0] = 10.0
    assert clock.progress(10_000).endswith("ETA after learning starts")
    now[0] = 110.0
    assert clock.progress(15_000).endswith("ETA 28m20s")
    resumed = Clock(50_000, 100_000, learning_starts=10_000)  # (resumed past --learning-starts: its own rate)
    now[0] = 210.0
    assert resumed.progress(60_000).endswith("ETA 6m40s")  # (10000 steps in 100 s, 40000 left)


def test_a_wall_clock_set_back_or_forward_changes_no_speed_and_no_eta(monkeypatch, tmp_path):
    """The wall clock set back an hour mid-run (NTP, a resumed laptop, a migrated VM) made the loop's charts/SPS
    and progress line negative ("SPS -0.3", "elapsed -1h59m50s") and the sweep's ETA negative: durations are taken
    from the monotonic clock, which only moves forward; timestamps (folder names, events) stay wall-clock."""
    wall, steady = [1_800_000_000.0], [100.0]
    monkeypatch.setattr(time, "time", lambda: wall[0])
    monkeypatch.setattr(time, "monotonic", lambda: steady[0])
    clock = Clock(0, 1000, learning_starts=0)
    wall[0] -= 3600.0  # set back an hour while 10 s pass
    steady[0] += 10.0
    assert clock.window_sps(100) == pytest.approx(10.0)
    assert clock.progress(100).startswith("step      100/1000  SPS   10.0  elapsed 0m10s  ETA 1m30s")
    run = sweep.Run("Hopper-v4__dense__s1", "Hopper-v4", "dense", None, 1, 1000, "plad_sac_jax.py", ())
    status = sweep.Status(str(tmp_path), [run], sweep.Args(grid="custom"), ["sweep.py"])
    status.set(run.name, status="running")
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / f"{run.name}.log").write_text("step      100/1000  SPS\n")
    status.eta()  # (the step the sweep found it at)
    (tmp_path / "logs" / f"{run.name}.log").write_text("step      200/1000  SPS\n")
    wall[0] += 7200.0  # and forward two hours while 10 s pass
    steady[0] += 10.0
    assert status.eta() == pytest.approx(80.0) and "[sweep 0m10s]" in status.line()


def test_a_replay_memory_that_cannot_fit_is_refused_before_anything_is_written(monkeypatch, tmp_path):
    """A DQN with a 1M-frame memory (6.6 GiB once full) in a SLURM job of --mem-gb 4 started, and would have been
    killed for memory some 600k frames in, its work since the last checkpoint lost (numpy's zeros take memory only
    as the rows are written): now one line naming --buffer-size and the limit, before the run folder is made."""
    monkeypatch.setenv("SLURM_MEM_PER_NODE", "4096")
    with pytest.raises(SystemExit) as exc:
        dqn.main(dqn.Args(buffer_size=1_000_000, total_timesteps=400, learning_starts=100, runs_dir=str(tmp_path / "runs")))
    message = str(exc.value)
    assert message.startswith("error: --buffer-size 1000000: the replay buffer fills to 6.6 GiB") and "\n" not in message
    assert "4.0 GiB of the SLURM job's --mem (4096 MB)" in message and not (tmp_path / "runs").exists()


def test_the_memory_limit_is_the_tightest_of_the_machine_the_job_and_every_cgroup_above(monkeypatch, tmp_path):
    """cgroup v2 limits nest: a job's own memory.max can be "max" under a parent of 2 GiB, which is what holds."""
    from plad_utils.machine import memory_limit
    monkeypatch.delenv("SLURM_MEM_PER_NODE", raising=False)
    monkeypatch.delenv("SLURM_MEM_PER_CPU", raising=False)
    (tmp_path / "meminfo").write_text("MemTotal:       16000000 kB\nMemFree:        1000 kB\n")
    (tmp_path / "cgroup").write_text("0::/slurm/job_7/step_0\n")
    for path, value in (("slurm", str(2 * 2**30)), ("slurm/job_7", "max"), ("slurm/job_7/step_0", "max")):
        (tmp_path / "fs" / path).mkdir(parents=True)
        (tmp_path / "fs" / path / "memory.max").write_text(value + "\n")
    found = memory_limit(str(tmp_path / "fs"), str(tmp_path / "cgroup"), str(tmp_path / "meminfo"))
    assert found == (2 * 2**30, f"its cgroup's limit ({tmp_path / 'fs' / 'slurm' / 'memory.max'})")
    (tmp_path / "cgroup").write_text("4:memory:/docker/abc\n0::/\n")  # v1, the limit at the mount's root (namespaced)
    (tmp_path / "fs" / "memory").mkdir()
    (tmp_path / "fs" / "memory" / "memory.limit_in_bytes").write_text(str(3 * 2**30))
    assert memory_limit(str(tmp_path / "fs"), str(tmp_path / "cgroup"), str(tmp_path / "meminfo"))[0] == 3 * 2**30
    monkeypatch.setenv("SLURM_MEM_PER_CPU", "512")
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "2")
    assert memory_limit(str(tmp_path / "fs"), str(tmp_path / "cgroup"), str(tmp_path / "meminfo")) == \
        (2**30, "the SLURM job's --mem-per-cpu (512 MB x 2 CPUs)")


def test_a_job_cancelled_while_it_checkpoints_at_its_time_limit_is_not_requeued(monkeypatch, tmp_path):
    """On a real SLURM, a scancel during a job's time-limit checkpoint was undone: submitit's requeue takes a cancelled
    job back (scontrol requeue works on it), and the cancelled run trained to its end. The job asks SLURM first."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    scontrol = bin_dir / "scontrol"
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("SLURM_JOB_ID", "12")
    job = sweep.TrainingJob(sweep.Run("r", "Hopper-v4", "dense", None, 1, 1000, "plad_sac_jax.py", ()), str(tmp_path),
                            sweep.Args(grid="custom"))
    scontrol.write_text("#!/bin/sh\necho 'JobId=12 JobName=sweep-custom'\necho '   JobState=CANCELLED Reason=None'\n")
    scontrol.chmod(0o755)
    assert job.checkpoint() is None  # (submitit then ends the job unfinished: the next submission resumes the run)
    scontrol.write_text("#!/bin/sh\necho '   JobState=RUNNING Reason=None'\n")
    assert job.checkpoint() is not None  # (a time limit or a preemption: requeued)


def test_a_total_of_0_is_named_before_any_flag_of_a_part():
    """--total-timesteps 0 --collection-after-reset 300 named the memory reset ("sets PlaD's memory reset, which
    this run does not have"): every run-length default is left unset at 0. --total-timesteps is named."""
    for module in (sac, dqn):
        with pytest.raises(SystemExit, match="--total-timesteps must be a positive integer, got 0"):
            module.resolve_args(module.Args(total_timesteps=0, collection_after_reset=300))


def test_a_lock_held_by_a_child_names_its_dead_stamper_as_not_running(tmp_path, tiny_run):
    """A lock held by a process that did not stamp it (a child that inherited the descriptor) was reported as held
    by the pid of the earlier, finished writer that stamped it. That pid is checked: not running, it is said."""
    r = copy_of(tiny_run, tmp_path)
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    import socket
    (r / "writer.lock").write_text(f"pid {gone.stdout.strip()} on {socket.gethostname()}")
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'rb'); "
                               "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(120)",
                               str(r / "writer.lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert_one_line_error(run("plad_sac_jax.py", "--resume", str(r)),
                              f"another process (last writer pid {gone.stdout.strip()}, not running)")
    finally:
        holder.kill()
        holder.wait()


def test_a_copied_script_that_cannot_run_is_named_with_its_cause(tmp_path):
    """sweep.py --script my-copy.py, "my copy.py", copy.py (shadows the standard library), a copy with a syntax
    error and a file without the script's attributes each ended in 'would fail: File "<string>", line 1': the copy
    was imported by its name. It is imported by its path: the first two run; the others are named with the cause."""
    import shutil
    import sweep
    base = ["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", "1", "--total-timesteps", "1500",
            "--launcher", "print", "--sweep-dir", str(tmp_path / "s")]
    for name in ("my-copy.py", "my copy.py"):
        shutil.copy(os.path.join(ROOT, "plad_sac_jax.py"), tmp_path / name)
        assert sweep.main(base + ["--script", str(tmp_path / name), "--", "--learning-starts", "200"]) == 0
    shutil.copy(os.path.join(ROOT, "plad_sac_jax.py"), tmp_path / "copy.py")
    (tmp_path / "broken.py").write_text(open(os.path.join(ROOT, "plad_sac_jax.py")).read() + "\ndef broken(:\n")
    (tmp_path / "bare.py").write_text('# a SCRIPT with algorithm="sac" was here\n')
    for name, cause in (("copy.py", "shadows the module copy"), ("broken.py", "a syntax error at line"),
                        ("bare.py", "defines no Args and no resolve_args")):
        with pytest.raises(SystemExit, match=cause):
            sweep.main(base + ["--script", str(tmp_path / name)])


def test_hand_crafted_checkpoints_and_wrong_types_are_one_line(tmp_path, tiny_run):
    """Found by this round's battery: a checkpoint whose step is a string, or whose stored arguments have a wrong
    type (gamma "0.9"), ended --resume in a TypeError's traceback; so did Args(gamma="0.9") from Python."""
    import glob
    for name, craft, words in (("step", lambda c: c.update(step="600"), "holds no step count"),
                               ("no_args", lambda c: c.update(args="[1, 2]"), "holds no arguments of a run"),
                               ("args", lambda c: c.update(args=json.dumps({**json.loads(c["args"]), "gamma": "0.9"})),
                                "--gamma must be a number, got '0.9'")):
        r = copy_of(tiny_run, tmp_path, name)
        for path in glob.glob(str(r / "checkpoints" / "step_*.msgpack")):
            payload = read_checkpoint(path)
            craft(payload)
            with open(path, "wb") as f:
                f.write(checkpoint_bytes(payload))
        assert_one_line_error(run("plad_sac_jax.py", "--resume", str(r)), words)
    for module, kw, words in ((sac, dict(gamma="0.9"), "--gamma must be a number, got '0.9' (str)"),
                              (sac, dict(total_timesteps=1.5), "--total-timesteps must be an integer"),
                              (dqn, dict(save_model=1), "--save-model must be true or false")):
        with pytest.raises(SystemExit, match=words.replace("(", r"\(").replace(")", r"\)")):
            module.resolve_args(module.Args(**kw))


def test_a_backend_this_machine_lacks_is_one_line(tmp_path):
    """JAX_PLATFORMS=gpu on a machine without one ended in JAX's traceback before anything was checked."""
    out = subprocess.run([sys.executable, "plad_sac_jax.py", *SCRIPTS["sac"][2], "--runs-dir", str(tmp_path / "runs")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, "JAX_PLATFORMS": "nonesuch"})
    assert_one_line_error(out, "JAX has no usable backend with JAX_PLATFORMS='nonesuch'")
    assert not (tmp_path / "runs").exists()


def test_report_names_an_edited_args_json_and_non_finite_returns(tmp_path):
    """An args.json edited by hand (seed "one") ended report.py in a ValueError's traceback; a run whose evaluations
    held NaN or inf was scored NaN and reported as "no dense reference" for its env. Each is listed with its cause."""
    import report
    from test_sweep_report import H, write_run
    write_run(tmp_path, "dense", H, "dense", 1, [0, 100, 200, 400])
    write_run(tmp_path, "nan", H, "plad", 1, [0, 100, float("nan"), float("inf")])
    edited = write_run(tmp_path, "edited", H, "plad", 2, [0, 100, 200, 400])
    edited_path = os.path.join(edited, "args.json")
    with open(edited_path) as f:
        args = json.load(f)
    with open(edited_path, "w") as f:
        json.dump({**args, "seed": "one"}, f)
    report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r"), "--bootstrap-reps", "20"])
    text = (tmp_path / "r" / "report.md").read_text()
    assert "nan: eval/episodic_return is NaN or inf at step 2250" in text
    assert "edited: args.json's 'seed' is 'one'" in text and "no finished dense SAC run" not in text


# --- Faults, fifth round (issue 55): the sweep -------------------------------------------------------------


def finished_run(sweep_dir, name, steps, done=None):
    """A run folder of a sweep as a finished run leaves it, without checkpoints: its done.json only."""
    run = os.path.join(sweep_dir, "runs", name)
    os.makedirs(run)
    with open(os.path.join(run, "done.json"), "w") as f:
        json.dump({"total_timesteps": steps} if done is None else done, f)
    return run


GRID = ["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", "1"]


@pytest.mark.parametrize("done", [{"total_timesteps": "abc"}, {"total_timesteps": None}, {"total_timesteps": [1]}, [1]])
def test_a_done_json_that_holds_no_step_count_is_an_unfinished_run(tmp_path, capsys, done):
    """done.json with "abc", null or [1] was a TypeError in is_done, even under --dry-run (item 8)."""
    finished_run(tmp_path, "Hopper-v4__dense__s1", 0, done=done)
    assert sweep.main(GRID + ["--total-timesteps", "20000", "--sweep-dir", str(tmp_path), "--dry-run"]) == 0
    assert "start   Hopper-v4__dense__s1" in capsys.readouterr().out


def test_a_finished_run_is_never_moved_aside_and_retrained_for_a_longer_total(tmp_path, capsys):
    """--total-timesteps 40000 over a run finished at 20000 without a checkpoint renamed it .incomplete-2 in silence and
    trained it again from step 0; report.py then listed neither (item 2). It is refused, naming the flag and the
    folder; a shorter total lets the longer run stand in, and says so."""
    run = finished_run(tmp_path, "Hopper-v4__dense__s1", 20000)
    with pytest.raises(SystemExit, match="--total-timesteps 40000: run Hopper-v4__dense__s1 finished at 20000 steps and "
                                         "has no checkpoint to continue from"):
        sweep.main(GRID + ["--total-timesteps", "40000", "--sweep-dir", str(tmp_path)])
    assert os.listdir(os.path.join(tmp_path, "runs")) == ["Hopper-v4__dense__s1"] and os.path.isfile(run + "/done.json")
    assert sweep.main(GRID + ["--total-timesteps", "15000", "--sweep-dir", str(tmp_path)]) == 0
    assert "finished at 20000 steps, past this grid's: report.py --at-step 15000 scores it there" in capsys.readouterr().out


def test_workers_are_capped_at_the_runs_left(tmp_path, monkeypatch):
    """--workers 1000000 over a sweep whose runs are all done started a million threads, 2.2 GB, deaf to SIGTERM
    (item 1): no thread starts where no run is left."""
    finished_run(tmp_path, "Hopper-v4__dense__s1", 20000)
    started = []
    real = sweep.threading.Thread
    monkeypatch.setattr(sweep.threading, "Thread", lambda *a, **k: started.append(1) or real(*a, **k))
    assert sweep.main(GRID + ["--total-timesteps", "20000", "--sweep-dir", str(tmp_path), "--workers", "1000"]) == 0
    assert started == []


def test_an_error_in_a_worker_makes_the_sweep_fail(tmp_path, monkeypatch):
    """sweep.json's "attempts": "many" was a worker thread's TypeError, the run left pending, and the sweep exited 0:
    a scheduler read success (item 9). The count is taken as 0 again, and any error in a worker exits 1."""
    os.makedirs(tmp_path / "runs")
    (tmp_path / "sweep.json").write_text(json.dumps({"runs": {"Hopper-v4__dense__s1": {"attempts": "many"}}}))
    monkeypatch.setattr(sweep, "check_run_flags", lambda *a: None)
    calls = []
    monkeypatch.setattr(sweep, "run_once", lambda run, *a: calls.append(run.name) or 0)
    assert sweep.main(GRID + ["--total-timesteps", "20000", "--sweep-dir", str(tmp_path), "--workers", "1"]) == 0
    assert calls == ["Hopper-v4__dense__s1"]
    monkeypatch.setattr(sweep, "run_once", lambda *a: 1 / 0)
    assert sweep.main(GRID + ["--total-timesteps", "20000", "--sweep-dir", str(tmp_path), "--workers", "1"]) == 1


@pytest.mark.parametrize("script", [sac, dqn])
def test_a_total_past_any_run_is_named_as_such(script):
    """--total-timesteps 99999999999999999999 blamed --prune-start and --prune-end: 0.2 x it rounds in a float
    (issue 55, item 13)."""
    with pytest.raises(SystemExit, match="--total-timesteps must be at most 1,000,000,000,000,000 .*got 99999999999999999999"):
        script.resolve_args(dataclasses.replace(script.Args(), total_timesteps=99999999999999999999))


@pytest.mark.parametrize("case", ["an extra member", "rows past its name", "a range past the buffer"])
def test_a_buffer_file_is_checked_before_it_is_decompressed(tmp_path, tiny_run, case):
    """A small buffer file holding an extra compressed member of 256 MB was decompressed whole on --resume, and rows
    whose first/last disagreed with the file's name made write_rows index (or allocate) what the name never said
    (issue 55, item 12: whatever is read from a user). One line each, before any member is read."""
    import glob
    r = copy_of(tiny_run, tmp_path, name=case.replace(" ", "_"))
    rows = sorted(glob.glob(str(r / "checkpoints" / "buffer" / "*.npz")))[-1]
    saved = dict(np.load(rows))
    if case == "an extra member":
        saved["extra"] = np.zeros(1 << 26, np.float32)
        np.savez_compressed(rows, **saved)
        assert os.path.getsize(rows) < 1 << 20  # (256 MB, compressed to under 1 MB)
        message = "holds members it should not: extra"
    elif case == "rows past its name":
        saved["last"] = np.int64(10**12)
        np.savez(rows, **saved)
        message = "are not those its name says"
    else:
        os.rename(rows, rows.replace(os.path.basename(rows), "rows_000000000000_999999999999.npz"))
        ckpt = sorted(glob.glob(str(r / "checkpoints" / "*.msgpack")))[-1]
        raw = read_checkpoint(ckpt)
        raw["buffer"]["files"] = [f if f != os.path.basename(rows) else "rows_000000000000_999999999999.npz"
                                  for f in raw["buffer"]["files"]]
        save_atomic(ckpt, checkpoint_bytes(raw))
        message = "do not fit a buffer of"
    out = run("plad_sac_jax.py", "--resume", str(r))
    assert_one_line_error(out, "buffer file", message)
