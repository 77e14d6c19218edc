"""What this machine gives a run: its CPU's name (every benchmark figure says it), a usable JAX backend, and memory
(the networks' and the buffer's allocation, and the tightest limit the buffer must fit under once full).

TRY NOT TO MODIFY.
"""

import contextlib
import os
import subprocess
from typing import Optional

import jax

from plad_utils.flags import fail


def cpu_model() -> str:
    """The CPU's model name as lscpu prints it (/proc/cpuinfo's where lscpu is missing): every benchmark figure says
    which machine gave it."""
    try:
        lines = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout.splitlines()
        return next(line.split(":", 1)[1].strip() for line in lines if line.startswith("Model name"))
    except (OSError, StopIteration):
        try:
            with open("/proc/cpuinfo") as f:
                return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
        except (OSError, StopIteration):
            return "unknown CPU"


def check_jax_backend():
    """JAX_PLATFORMS naming a backend this machine lacks (gpu without a GPU) is one line, not a traceback."""
    try:
        jax.devices()
    except RuntimeError as e:
        why = str(e).strip().splitlines()[-1][:200]
        fail(f"JAX has no usable backend with JAX_PLATFORMS={os.environ.get('JAX_PLATFORMS', '')!r} ({why}); unset "
             "JAX_PLATFORMS to let JAX choose, or set it to cpu")


@contextlib.contextmanager
def allocating():
    """Around the networks' and the buffer's allocation, before the run folder is made: memory that cannot be
    had (XLA's RESOURCE_EXHAUSTED, numpy's MemoryError) is one line, and nothing is written."""
    try:
        yield
    except Exception as e:  # noqa: BLE001 - XLA's runtime error has no public class to catch
        if not (isinstance(e, MemoryError) or "RESOURCE_EXHAUSTED" in str(e)):
            raise
        fail(f"the networks or the buffer do not fit in memory ({str(e).splitlines()[0][:200] or type(e).__name__}); "
             "give a smaller --hidden-dim or --buffer-size")


def memory_limit(cgroup_root: str = "/sys/fs/cgroup", proc_cgroup: str = "/proc/self/cgroup",
                 meminfo: str = "/proc/meminfo") -> Optional[tuple]:
    """(bytes, what) of the tightest memory limit this process runs under, or None where none can be read: the
    machine's RAM, a SLURM job's --mem (SLURM_MEM_PER_NODE, or SLURM_MEM_PER_CPU x its CPUs, which SLURM sets whether
    or not its cgroups enforce them), and the process's cgroup (v2 memory.max of it and of every parent, v1
    memory.limit_in_bytes)."""
    limits = []
    try:
        with open(meminfo) as f:
            kb = next(int(line.split()[1]) for line in f if line.startswith("MemTotal:"))
        limits.append((kb * 1024, "this machine's memory"))
    except (OSError, StopIteration, ValueError, IndexError):
        pass
    per_node, per_cpu = os.environ.get("SLURM_MEM_PER_NODE", ""), os.environ.get("SLURM_MEM_PER_CPU", "")
    cpus = os.environ.get("SLURM_CPUS_PER_TASK") or os.environ.get("SLURM_CPUS_ON_NODE") or "1"
    if per_node.isdigit() and int(per_node) > 0:
        limits.append((int(per_node) * 2**20, f"the SLURM job's --mem ({per_node} MB)"))
    elif per_cpu.isdigit() and int(per_cpu) > 0 and cpus.isdigit():
        limits.append((int(per_cpu) * int(cpus) * 2**20, f"the SLURM job's --mem-per-cpu ({per_cpu} MB x {cpus} CPUs)"))
    try:
        with open(proc_cgroup) as f:
            lines = [line.rstrip("\n").split(":", 2) for line in f]
    except OSError:
        lines = []
    for _, controllers, path in (parts for parts in lines if len(parts) == 3):
        if controllers == "":  # v2: this cgroup's memory.max and its parents' (a namespaced path may not exist)
            files = [os.path.join(cgroup_root, p.lstrip("/"), "memory.max") for p in parent_paths(path)]
        elif "memory" in controllers.split(","):  # v1
            files = [os.path.join(cgroup_root, "memory", p.lstrip("/"), "memory.limit_in_bytes") for p in parent_paths(path)]
        else:
            continue
        for name in files:
            try:
                with open(name) as f:
                    value = f.read().strip()
            except OSError:
                continue
            if value.isdigit() and int(value) < 2**60:  # ("max", or v1's 2**63-ish: no limit)
                limits.append((int(value), f"its cgroup's limit ({name})"))
    return min(limits) if limits else None


def parent_paths(path: str) -> list:
    """/a/b -> ["/a/b", "/a", "/"]."""
    out = [path]
    while path not in ("/", ""):
        path = os.path.dirname(path)
        out.append(path)
    return out


def resident_bytes() -> int:
    """This process's resident memory now (VmRSS), 0 where it cannot be read."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmRSS:"))
    except (OSError, StopIteration, ValueError, IndexError):
        return 0


def check_memory(buffer_bytes: int, flag: str):
    """Before the run folder is made: a replay buffer that cannot fit (with what the process holds already: JAX, the
    networks, the envs) under the tightest memory limit is one line, not a kill for memory hours in, when the buffer
    has filled (numpy's zeros take memory only as rows are written). `flag`: the setting to name ("--buffer-size N")."""
    found = memory_limit()
    if found is None:
        return
    limit, what = found
    held = resident_bytes()
    if held + buffer_bytes > limit:
        fail(f"{flag}: the replay buffer fills to {buffer_bytes / 2**30:.1f} GiB, which with the {held / 2**30:.1f} GiB this "
             f"process holds already is more than the {limit / 2**30:.1f} GiB of {what}; it would be killed for memory when "
             f"the buffer filled: give a smaller {flag.split()[0]} (or more memory)")
