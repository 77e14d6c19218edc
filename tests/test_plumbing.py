"""The run plumbing both training scripts carry (run folder, checkpoints, resume, signals): one text,
one behaviour. Bugs caught: a fix made to one script's copy and not the other's (the copies had
drifted before: the rule for skipping a bad checkpoint differed, and in the SAC script it hung on
the word "format" in an error message); a damaged newest checkpoint that stops a resume instead of
falling back; another script's checkpoint taken as this one's."""

import os

import pytest
from flax import serialization

import plad_dqn_jax as dqn
import plad_sac_jax as sac

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MARKER = "# RUN PLUMBING:"


def plumbing_section(script: str) -> str:
    with open(os.path.join(ROOT, script)) as f:
        text = f.read()
    assert text.count(MARKER) == 1, script
    return text[text.index(MARKER):]


def test_the_plumbing_sections_of_both_scripts_are_the_same_text():
    a, b = plumbing_section("plad_sac_jax.py"), plumbing_section("plad_dqn_jax.py")
    if a != b:
        first = next(i for i, (x, y) in enumerate(zip(a.splitlines(), b.splitlines())) if x != y)
        pytest.fail(f"the sections differ from their line {first + 1}: {a.splitlines()[first]!r}")


def write_checkpoint(script, path, step, files=(), **extra):
    payload = {"format_version": script.CHECKPOINT_FORMAT, "algorithm": script.ALGORITHM, "step": step,
               "buffer": {"files": list(files)}, **extra}
    with open(path, "wb") as f:
        f.write(serialization.msgpack_serialize(payload))


@pytest.mark.parametrize("script", [sac, dqn], ids=["sac", "dqn"])
def test_a_damaged_newest_checkpoint_falls_back_to_the_previous_one(tmp_path, script, capsys):
    ckpts = tmp_path / "checkpoints"
    (ckpts / script.ROWS_DIR).mkdir(parents=True)
    (ckpts / script.ROWS_DIR / "rows_000000000000_000000000010.npz").write_bytes(b"x")
    write_checkpoint(script, ckpts / "step_00000100.msgpack", 100, files=["rows_000000000000_000000000010.npz"])
    write_checkpoint(script, ckpts / "step_00000200.msgpack", 200, files=["rows_000000000010_000000000020.npz"])
    good = (ckpts / "step_00000100.msgpack").read_bytes()
    (ckpts / "step_00000300.msgpack").write_bytes(good[: len(good) // 2])  # truncated
    path, ckpt = script.newest_complete_checkpoint(str(tmp_path))
    assert path.endswith("step_00000100.msgpack") and ckpt["step"] == 100
    out = capsys.readouterr().out
    assert "step_00000300.msgpack cannot be read" in out and "misses its" in out  # both skips said


@pytest.mark.parametrize("script, other", [(sac, dqn), (dqn, sac)], ids=["sac", "dqn"])
def test_another_scripts_checkpoint_is_refused_in_one_line(tmp_path, script, other):
    (tmp_path / "checkpoints").mkdir()
    write_checkpoint(other, tmp_path / "checkpoints" / "step_00000100.msgpack", 100)
    with pytest.raises(SystemExit) as exc:
        script.newest_complete_checkpoint(str(tmp_path))
    message = str(exc.value)
    assert message.startswith("error: --resume") and repr(other.ALGORITHM) in message and "\n" not in message


@pytest.mark.parametrize("script", [sac, dqn], ids=["sac", "dqn"])
def test_a_failed_atomic_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, script):
    path = tmp_path / "args.json"
    path.write_bytes(b"old")

    def broken(f):
        f.write(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        script.save_atomic(str(path), broken)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["args.json"]
