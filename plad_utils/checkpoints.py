"""Checkpoint files: their format (msgpack with a CRC-32, flax's encoding of arrays), the buffer's row files,
finding the newest complete checkpoint of a run folder, and reading a saved model (--eval-model).

TRY NOT TO MODIFY. No file a run reads can run code: a checkpoint is msgpack, whose only extension types read
here are flax's arrays and numpy scalars (`read_msgpack`), and buffer rows are .npz read without pickle. Reading
needs numpy and msgpack, not JAX: a checkpoint can be inspected where JAX is not installed. Writing one
(`checkpoint_bytes`) uses flax's own encoder, in the training process, where JAX is.
"""

import dataclasses
import glob
import json
import os
import re
import typing
import zipfile
import zlib

import msgpack
import numpy as np

from plad_utils.flags import fail

if typing.TYPE_CHECKING:
    from plad_utils.run import Script


# flax's msgpack encoding of arrays (flax.serialization): an extension of type 1 holds (shape, dtype name, the C-order
# bytes) of an ndarray, type 3 a numpy scalar the same way. Read here without flax, so without JAX; no other
# extension type is read, and an array's bytes must be its shape's.
MSGPACK_NDARRAY, MSGPACK_NPSCALAR = 1, 3


def _ndarray(data: bytes) -> np.ndarray:
    shape, name, buffer = msgpack.unpackb(data, raw=True)
    dtype = np.dtype(name.decode() if isinstance(name, bytes) else name)
    if dtype.kind not in "biufc":
        raise ValueError(f"an array of dtype {dtype} (only numbers are read)")
    return np.frombuffer(buffer, dtype=dtype).reshape(shape, order="C")


def _ext(code: int, data: bytes):
    if code == MSGPACK_NDARRAY:
        return _ndarray(data)
    if code == MSGPACK_NPSCALAR:
        return _ndarray(data)[()]
    raise ValueError(f"a msgpack extension of type {code}, not an array")


def read_msgpack(data: bytes):
    """What flax.serialization.msgpack_restore gives for a file flax.serialization.msgpack_serialize wrote (its
    arrays read-only, as flax's are), with numpy and msgpack alone. Raises ValueError (or msgpack's errors) on
    anything else."""
    return msgpack.unpackb(data, ext_hook=_ext, raw=False, strict_map_key=False)


def read_saved_model(path: str, args_type: type):
    """--eval-model: (run folder, the run's Args from its args.json, the saved weights); raises what reading raises."""
    run_dir = os.path.dirname(os.path.abspath(path))
    with open(os.path.join(run_dir, "args.json")) as f:
        stored = json.load(f)
    with open(path, "rb") as f:
        weights = read_msgpack(f.read())
    known = {f.name for f in dataclasses.fields(args_type)}
    if not isinstance(stored, dict) or set(stored) - known:  # (another script's run: a SAC model given to the DQN)
        raise ValueError(f"its run's args.json has flags this script does not know "
                         f"({', '.join(sorted(set(stored) - known)[:3]) if isinstance(stored, dict) else 'not an object'})")
    return run_dir, args_type(**{k: v for k, v in stored.items() if k in known}), weights


def rng_state(generator: np.random.Generator) -> str:
    return json.dumps(generator.bit_generator.state)


def set_rng_state(generator: np.random.Generator, state: str):
    generator.bit_generator.state = json.loads(state)


# A checkpoint is checkpoints/step_{N:08d}.msgpack (everything but the buffer) plus the buffer's
# rows added since the previous checkpoint, checkpoints/{script.rows_dir}/rows_{first}_{last}.npz,
# written first: a checkpoint's cost grows with the steps since the last one, not with the buffer.
# A checkpoint is complete when its msgpack reads and every row file it lists exists.
ROW_FILE = re.compile(r"rows_\d{12}_\d{12}\.npz")  # a buffer file's name, and nothing else, in a checkpoint


def ring_pieces(first: int, last: int, capacity: int) -> list:
    """[first, last) split where it wraps around a ring of `capacity` slots: each piece is one
    contiguous slice of the arrays (written without a copy)."""
    pieces = []
    while first < last:
        end = min(last, (first // capacity + 1) * capacity)
        pieces.append((first, end))
        first = end
    return pieces


def row_file_limits(buffer, name: str) -> dict:
    """The bytes each member of a buffer file rows_{first}_{last}.npz can hold (safe_files.check_npz_members): its
    rows of each of the buffer's fields, no more rows than the buffer holds; its run_id and two counters."""
    first, last = rows_range(name)
    if not 0 <= first < last or last - first > buffer.capacity:
        raise ValueError(f"its rows {first}..{last} do not fit a buffer of {buffer.capacity}")
    return {"run_id": 1024, "first": 64, "last": 64,
            **{k: (last - first) * getattr(buffer, k)[:1].nbytes for k in buffer.FIELDS}}


def rows_range(name: str) -> tuple:
    """(first, last) of a buffer file rows_{first}_{last}.npz: the rows first..last-1 ever added."""
    first, last = name[len("rows_"):-len(".npz")].split("_")
    return int(first), int(last)


class DamagedCheckpoint(ValueError):
    """A checkpoint that cannot be used as it is on disk (truncated, corrupt, a buffer file missing or
    damaged): resuming a run folder falls back to the next older one."""


def checkpoint_bytes(payload: dict) -> bytes:
    """A checkpoint file: the msgpack of `payload` wrapped with its CRC-32, so that a damaged file is
    found on reading (the buffer's .npz files carry zip's own CRC-32 of every array)."""
    from flax import serialization  # (writing: in the training process, where JAX is)

    body = serialization.msgpack_serialize(payload)
    return serialization.msgpack_serialize({"crc32": zlib.crc32(body), "checkpoint": body})


def read_checkpoint(path: str) -> dict:
    """The payload of a checkpoint file (older formats: the file as it is); DamagedCheckpoint if it
    is truncated or its checksum does not match. A file that cannot be opened (permissions) is not damaged:
    one line, and nothing is skipped (a later checkpoint would overwrite an intact file)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        fail(f"checkpoint {path} cannot be opened ({e.strerror}); it is left as it is: fix its permissions and retry")
    try:
        outer = read_msgpack(data)
        if "crc32" not in outer:
            return outer
        if zlib.crc32(outer["checkpoint"]) != outer["crc32"]:
            raise ValueError("checksum mismatch")
        return read_msgpack(outer["checkpoint"])
    except Exception as e:  # noqa: BLE001 - a truncated or corrupt file: the same one-line answer
        raise DamagedCheckpoint(f"checkpoint {path} cannot be read ({type(e).__name__}: truncated or corrupt)")


def load_checkpoint_file(path: str, script: "Script") -> dict:
    """A checkpoint's dict. DamagedCheckpoint if it or a buffer file it lists is missing, truncated or
    corrupt; one line (SystemExit) if it is another script's or another format's."""
    ckpt = read_checkpoint(path)
    if ckpt.get("algorithm") != script.algorithm or ckpt.get("format_version") != script.checkpoint_format:
        why = (script.older_formats or {}).get(ckpt.get("format_version")) if ckpt.get("algorithm") == script.algorithm else None
        fail(f"--resume: checkpoint {path} is format {ckpt.get('format_version')!r} of {ckpt.get('algorithm')!r}; "
             f"{script.file} resumes format {script.checkpoint_format} of {script.algorithm!r}" + (f" ({why})" if why else ""))
    step = ckpt.get("step")
    if not isinstance(step, (int, np.integer)) or isinstance(step, bool) or step < 0:
        fail(f"--resume: checkpoint {path} holds no step count of a run (its 'step' is {step!r}); it was written by "
             "another script or version")
    ROWS_DIR = script.rows_dir
    files = ckpt["buffer"].get("files") if isinstance(ckpt.get("buffer"), dict) else None
    if not isinstance(files, list):
        fail(f"--resume: checkpoint {path} holds no list of buffer files; it was written by another script or version")
    crafted = [f for f in files if not (isinstance(f, str) and ROW_FILE.fullmatch(f))]
    if crafted:  # (a name that is a path would have the run read files outside its folder)
        fail(f"--resume: checkpoint {path} lists a buffer file {str(crafted[0])[:80]!r}, not a name "
             f"rows_{{first}}_{{last}}.npz of its {ROWS_DIR}/ folder; the checkpoints are kept as they are")
    for f in files:
        rows = os.path.join(os.path.dirname(path), ROWS_DIR, f)
        try:
            with zipfile.ZipFile(rows) as z:
                bad = z.testzip()  # reads every array and checks its CRC-32
        except (OSError, zipfile.BadZipFile) as e:
            raise DamagedCheckpoint(f"checkpoint {path}: its {ROWS_DIR} file {f} is missing or truncated ({type(e).__name__})")
        if bad is not None:
            raise DamagedCheckpoint(f"checkpoint {path}: its {ROWS_DIR} file {f} is corrupt ({bad} fails its CRC-32)")
    return ckpt


def newest_complete_checkpoint(resume: str, script: "Script"):
    """(path, checkpoint) of --resume: that file, or the newest complete checkpoint of a run
    folder (a damaged newer one is skipped with a warning). One line if there is none."""
    if os.path.isfile(resume):
        try:
            return resume, load_checkpoint_file(resume, script)
        except DamagedCheckpoint as e:
            fail(f"--resume: {e}")
    for path in sorted(glob.glob(os.path.join(resume, "checkpoints", "step_*.msgpack")), reverse=True):
        try:
            return path, load_checkpoint_file(path, script)
        except DamagedCheckpoint as e:
            print(f"warning: skipping {e}; trying the previous checkpoint", flush=True)
    fail(f"--resume {resume!r}: no complete checkpoint (a run folder with checkpoints/step_*.msgpack "
         "written with --checkpoint-freq, or one checkpoint file)")


def checkpoint_due(args, step: int) -> bool:
    """Every --checkpoint-freq steps; and, with --save-model, at the run's last step too, so that a disk that
    refuses the model at the end loses nothing: a --resume of the folder writes it again."""
    return bool(args.checkpoint_freq) and (step % args.checkpoint_freq == 0
                                           or (args.save_model and step == args.total_timesteps))
