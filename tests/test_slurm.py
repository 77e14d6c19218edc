"""sweep.py --launcher slurm against a real SLURM: a one-node cluster (munged, slurmctld, slurmd on this machine,
a one-partition slurm.conf in a temporary folder) started for these tests and shut down after them. Skipped,
saying why, where Debian's slurm-wlm and munge are not installed or the daemons do not start (.ci/run installs
them). Bugs caught: a job array whose runs differ from the local launcher's (a job on a node that does not bind
CPUs split XLA's kernels over every core), a requeued job that does not resume bit-exactly, a job at its time
limit that exits without a checkpoint (SLURM's SIGUSR2 then the job's SIGTERM had exited at once), a cancelled
job shown as finished, and a second submission that retrains what is done. The cluster holds a requeued job for
10 s (tools/slurm_local.sh: AuthInfo=cred_expire=10; SLURM's default is 120 s)."""

import os
import shutil
import subprocess
import sys
import time

import pytest

import sweep
from test_sweep_report import TINY as SHORT, log_actions

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tools"))
from same_scalars import differences, scalars  # noqa: E402

# the sweep's short runs, a little longer: a job is stopped while it runs, after its first checkpoint
TINY = [a if a != "1500" else "2400" for a in SHORT]
LIMITED = [a if a != "2400" else "100000" for a in TINY[:TINY.index("--seeds")] + ["--seeds", "3"] +
           TINY[TINY.index("--total-timesteps"):]]  # (cancelled once its job has been requeued at its time limit)
DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scontrol", "scancel")


def start_cluster(folder: str) -> dict:
    """A one-node SLURM of this machine's cores (tools/slurm_local.sh), its state and logs under `folder`: the
    environment its commands need (SLURM_CONF). pytest.skip with the reason where it cannot start."""
    missing = [d for d in DAEMONS if shutil.which(d) is None and not os.path.exists(f"/usr/sbin/{d}")]
    if missing:
        pytest.skip(f"no SLURM here ({', '.join(missing)} not installed: apt-get install slurm-wlm munge)")
    if os.geteuid() != 0:
        pytest.skip("a one-node SLURM needs root to start its daemons")
    env = dict(os.environ, SLURM_LOCAL=folder, SLURM_CONF=os.path.join(folder, "slurm.conf"))
    started = subprocess.run(["bash", os.path.join(ROOT, "tools", "slurm_local.sh"), "start"], env=env,
                             capture_output=True, text=True)  # (the one-node cluster a user starts the same way)
    if started.returncode != 0:
        pytest.skip(f"tools/slurm_local.sh start failed: {(started.stderr or started.stdout).strip()[-300:]}")
    deadline = time.time() + 60
    while time.time() < deadline:
        out = subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True)
        if out.returncode == 0 and out.stdout.strip() in ("idle", "mixed", "allocated"):
            return env
        time.sleep(1)
    stop_cluster(folder)
    pytest.skip(f"the one-node SLURM did not come up in 60 s (sinfo: {out.stdout.strip() or out.stderr.strip()})")


def stop_cluster(folder: str):
    subprocess.run(["bash", os.path.join(ROOT, "tools", "slurm_local.sh"), "stop"], env=dict(os.environ, SLURM_LOCAL=folder),
                   capture_output=True)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    folder = str(tmp_path_factory.mktemp("slurm"))
    env = start_cluster(folder)
    yield env
    subprocess.run(["scancel", "--user", "root"], env=env, capture_output=True)
    stop_cluster(folder)


def run_name(seed: int) -> str:  # (the flags after "--" are TINY's and LIMITED's alike)
    return f"Hopper-v4__dense__s{seed}__x" + sweep.hashlib.sha1(" ".join(TINY[TINY.index("--") + 1:]).encode()).hexdigest()[:6]


def wait_for(condition, timeout: float, what: str):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if condition():
            return
        time.sleep(0.2)
    raise AssertionError(f"waited {timeout:.0f} s for {what}")


def job_of(sweep_dir: str, name: str) -> str:
    return sweep.read_status(sweep_dir)[name]["job_id"]


@pytest.mark.slow
def test_a_job_array_requeued_and_cancelled_ends_as_the_local_launcher_and_a_time_limit_requeues(cluster, tmp_path):
    """Two short runs through a real sbatch, as a job array of one CPU each. Seed 1's job is requeued mid-run
    (`scontrol requeue`, as a preemption does): it resumes from its checkpoint and ends bit-exact with the local
    launcher's uninterrupted, pinned run. Seed 2's job is cancelled (`scancel`) after its first checkpoint: the
    sweep shows it unfinished, and the same command resubmits only it, which then ends as the local run too.
    Beside them, seed 3's job reaches its time limit (brought near by scontrol update once the run is in its loop):
    SLURM signals it (SIGUSR2, --signal-delay-s before its end), the run writes a checkpoint, and submitit requeues
    the job, which resumes the run (the resume's exactness after that pair of signals: test_resume.py)."""
    sweep_dir, local_dir = str(tmp_path / "slurm"), str(tmp_path / "local")
    grid = [sys.executable, "sweep.py", "custom", "--methods", "dense"]
    submit = grid + ["--launcher", "slurm", "--cpus-per-task", "1", "--mem-gb", "1", "--timeout-min", "30",
                     "--sweep-dir", sweep_dir, *TINY]
    out = subprocess.run(submit, cwd=ROOT, env=cluster, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "submitted 2 jobs" in out.stdout, out.stdout + out.stderr
    one, two = run_name(1), run_name(2)
    done = lambda name: os.path.exists(os.path.join(sweep_dir, "runs", name, "done.json"))  # noqa: E731
    ckpt = lambda name: sweep.has_checkpoint(os.path.join(sweep_dir, "runs", name)) and not done(name)  # noqa: E731
    wait_for(lambda: ckpt(one) and ckpt(two), 300, "both runs' first checkpoint")
    subprocess.run(["scancel", job_of(sweep_dir, two)], env=cluster, check=True)
    subprocess.run(["scontrol", "requeue", job_of(sweep_dir, one)], env=cluster, check=True)
    # seed 3, on the CPU seed 2 leaves, a run longer than this test: once it is in its loop (its first checkpoint), its
    # job's time limit is brought to 1-2 minutes from now (scontrol update), and SLURM signals it 60 s before its end
    # (its requeued job, of 2 minutes, starts with more than that plus SLURM's 30 s of slack: 90 s had it signalled,
    # and killed, at its start)
    limit_dir, three = str(tmp_path / "time-limit"), run_name(3)
    limited = subprocess.run(grid + ["--launcher", "slurm", "--cpus-per-task", "1", "--mem-gb", "1", "--timeout-min", "30",
                                     "--signal-delay-s", "60", "--sweep-dir", limit_dir, *LIMITED],
                             cwd=ROOT, env=cluster, capture_output=True, text=True, timeout=120)
    assert limited.returncode == 0 and "submitted 1 jobs" in limited.stdout, limited.stdout + limited.stderr
    wait_for(lambda: sweep.has_checkpoint(os.path.join(limit_dir, "runs", three)), 300, "the time-limited run's checkpoint")
    job = job_of(limit_dir, three)
    shown = subprocess.run(["scontrol", "show", "job", job], env=cluster, capture_output=True, text=True).stdout
    h, m, _ = (int(x) for x in shown.split("RunTime=")[1].split()[0].split("-")[-1].split(":"))
    subprocess.run(["scontrol", "update", f"JobId={job}", f"TimeLimit={h * 60 + m + 2}"], env=cluster, check=True)
    wait_for(lambda: "resume" in log_actions(limit_dir, three), 300, "the job at its time limit to be requeued")
    with open(os.path.join(limit_dir, "logs", f"{three}.log")) as f:
        log = f.read()
    assert "stopped by SIGUSR2" in log, log[-1500:]
    subprocess.run(["scancel", job], env=cluster, check=True)
    wait_for(lambda: done(one), 400, "the requeued run to finish")
    wait_for(lambda: subprocess.run(["squeue", "-h"], env=cluster, capture_output=True, text=True).stdout.strip() == "",
             120, "the queue to empty")
    assert not done(two)
    dry = subprocess.run(submit[:submit.index("--")] + ["--dry-run"] + submit[submit.index("--"):], cwd=ROOT, env=cluster, capture_output=True, text=True, timeout=120)
    assert f"skip    {one}" in dry.stdout and f"resume  {two}" in dry.stdout, dry.stdout + dry.stderr
    again = subprocess.run(submit, cwd=ROOT, env=cluster, capture_output=True, text=True, timeout=120)
    assert "submitted 1 jobs" in again.stdout and "1 runs already done" in again.stdout, again.stdout + again.stderr
    wait_for(lambda: done(two), 400, "the resubmitted run to finish")
    assert "resume" in log_actions(sweep_dir, one) and log_actions(sweep_dir, two)[-1] == "resume"
    local = subprocess.run(grid + ["--workers", "2", "--sweep-dir", local_dir, *TINY], cwd=ROOT, capture_output=True,
                           text=True, timeout=600)
    assert local.returncode == 0, local.stdout + local.stderr
    for name in (one, two):
        assert differences(scalars(os.path.join(sweep_dir, "runs", name)),
                           scalars(os.path.join(local_dir, "runs", name))) == [], name
