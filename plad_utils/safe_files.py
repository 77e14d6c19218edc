"""The files of run, sweep and report folders: written whole or not at all, and never through a symbolic link.

A run folder may come from an archive or a shared disk. A link inside it (`writer.lock`, `checkpoints/`, a
`*.tmp` file) must not let a run, a sweep or a report write, append to or delete a file outside it. So every
file the plumbing, `sweep.py`, `report.py` and `wsr_probe.py` write goes through `save_atomic` or
`open_append` here, and a link where a plain file or folder is expected is refused (`LinkRefused`, an OSError
whose strerror says so: the callers' one-line errors print it). Standard library only (`sweep.py` imports it).
"""

import errno
import os

NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)  # (every POSIX system has it)


class LinkRefused(OSError):
    """A symbolic link where the plumbing expects a plain file or folder of its own."""

    def __init__(self, path: str):
        super().__init__(errno.ELOOP, f"{path} is a symbolic link; nothing is written through a link", path)


def refuse_link(path: str):
    if os.path.islink(path):
        raise LinkRefused(path)


def save_atomic(path: str, data):
    """Write `data` (bytes, text, or a function that writes to a binary file object) to `path`: to a temporary file
    beside it (never following a link: one left there is removed, the link only), fsync, then rename over `path`.
    A reader never sees a half-written file; on failure (a full disk) the temporary file is removed and what `path`
    held before is left as it was. `path` itself a link: LinkRefused."""
    refuse_link(path)
    tmp = f"{path}.tmp"
    if os.path.lexists(tmp):  # (left by a process killed in here, or planted: a link is removed, not followed)
        os.remove(tmp)
    try:
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | NOFOLLOW, 0o644), "wb") as f:
            data(f) if callable(data) else f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.lexists(tmp):
            os.remove(tmp)
        raise


def open_append(path: str, encoding: str = "utf-8"):
    """`path` opened to append text (made if missing), never through a link (LinkRefused)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | NOFOLLOW, 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise LinkRefused(path) from None
        raise
    return os.fdopen(fd, "a", encoding=encoding)


def refuse_links_inside(folder: str, skip=("wandb",)):
    """LinkRefused for the first symbolic link inside `folder` (a file or a folder, at any depth; not followed).
    `folder` itself may be a link (a runs folder on another disk is the user's choice); `skip`: top-level folders
    whose links are a library's own (W&B's latest-run)."""
    for root, dirs, files in os.walk(folder):  # (os.walk follows no link)
        if root == folder:
            dirs[:] = [d for d in dirs if d not in skip]
        for name in dirs + files:
            refuse_link(os.path.join(root, name))


def remove_leftover_tmp(folder: str):
    """Remove the `*.tmp` files under `folder` (a process killed inside save_atomic leaves one), following no link:
    a `*.tmp` link is removed as a link, a linked folder is not entered."""
    for root, dirs, files in os.walk(folder):
        for name in files + [d for d in dirs if os.path.islink(os.path.join(root, d))]:
            if name.endswith(".tmp"):
                os.remove(os.path.join(root, name))


NPY_HEADER = 1 << 12  # the .npy header of one member of an .npz (numpy writes 128 bytes; some slack)


def check_npz_members(npz, limits: dict):
    """Before any member of an .npz is read (`npz`: numpy's NpzFile): it holds only the members `limits` names, and
    each one's declared uncompressed size, read from the zip's directory, is at most its limit in bytes (plus a
    header). A small file can hold a compressed member of gigabytes; decompressing it is the memory it eats.
    ValueError saying which member does not fit."""
    sizes = {info.filename[:-len(".npy")] if info.filename.endswith(".npy") else info.filename: info.file_size
             for info in npz.zip.infolist()}
    unknown = sorted(set(sizes) - set(limits))
    if unknown:
        raise ValueError(f"it holds members it should not: {', '.join(unknown[:5])}")
    for name, size in sizes.items():
        if size > limits[name] + NPY_HEADER:
            raise ValueError(f"its member {name} declares {size} bytes, more than the {limits[name]} it can hold")
