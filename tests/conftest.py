import atexit
import os
import shutil
import sys
import tempfile

# the scripts are single files at the repository root, imported by the tests
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# One JAX compilation cache for this test session, shared by its xdist workers and by every script
# they start (the variable is inherited): the many short runs of the same configuration (straight,
# killed, resumed) compile each large jit once instead of once per process. An executable comes
# back from the cache only for the same program, so no value changes; it is a fresh, empty folder
# for every session and removed at its end, so a session's timing never rests on an earlier one.
# Every compilation is cached, not only those over JAX's default 1 s: a run's many small jits took a third of a
# repeated short run's time (26 s against 39 s for the second of two 1200-step PlaD runs, 2-core AMD EPYC under load).
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="plad-tests-jax-cache-")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """The longest test first (tests/test_slurm.py, about 4 minutes against a real SLURM): xdist's worksteal gives
    each worker a contiguous share, and the long one last in a share ran alone at the end of the suite."""
    items.sort(key=lambda item: 0 if item.nodeid.startswith("tests/test_slurm.py") else 1)

