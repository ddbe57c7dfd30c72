"""Writing files so that a crash leaves either the old file or the new one, never half of one."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` (fsynced, mode as for a new file).

    ``suffix`` lets writers that insist on an extension (``np.savez`` adds ``.npz``) keep it.
    """
    path = Path(path)
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(temporary)
    try:
        yield tmp
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the mode any other new file gets
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 text with Unix newlines atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8", newline="\n")


def load_npz(path: str | os.PathLike[str], *, version: int, required: tuple[str, ...] = (),
             error: type[ValueError] = ValueError, missing_hint: str = "no such file") -> dict:
    """All arrays of a versioned ``.npz`` (never unpickling), or ``error`` naming the file and what is wrong:
    missing file, not an npz, another ``format_version``, missing fields."""
    import numpy as np

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except FileNotFoundError:
        raise error(f"{path}: {missing_hint}") from None
    except (OSError, ValueError) as exc:
        raise error(f"{path}: not a readable .npz file ({exc})") from None
    try:
        found = int(arrays.get("format_version", -1))
    except (TypeError, ValueError):
        found = -1
    if found != version:
        raise error(f"{path}: format_version {found}, this vhcap reads {version}")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise error(f"{path}: missing {', '.join(missing)}")
    return arrays
