"""Bad input and damaged runs, typed as a user types them: one line naming the flag or file, a
non-zero exit, nothing written. Each case below was accepted silently or ended in a traceback
before (issue 22): a run name that escaped --runs-dir, a resume that ignored a flag given at its
default value, a resume to a total below the checkpoint's step, a refill smaller than a batch."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest

import plad_dqn_jax as dqn
import plad_sac_jax as sac
import run_plumbing as rp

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
    (ckpt_dir / f"step_{step:08d}.msgpack").write_bytes(rp.checkpoint_bytes(payload))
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
    merged = rp.resume_args(sac.SCRIPT, given, stored, named={"resume", "prune_method", "total_timesteps", "log_freq"})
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
    assert rp.flags_given(["--prune-method", "plad", "--no-dwr", "--seed=3", "--resume", "r"], sac.Args) == \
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
