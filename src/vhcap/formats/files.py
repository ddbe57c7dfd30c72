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


#: Deflate cannot expand data by more than about 1032:1; a zip member that claims more is lying about its size.
_MAX_DEFLATE_RATIO = 1100
_CHUNK = 1 << 20


def load_npz(path: str | os.PathLike[str], *, version: int, required: tuple[str, ...] = (),
             error: type[ValueError] = ValueError, missing_hint: str = "no such file") -> dict:
    """All arrays of a versioned ``.npz`` (never unpickling), or ``error`` naming the file and what is wrong:
    missing file, not an npz, another ``format_version``, missing fields.

    The file is outside input, so it is read member by member: each ``.npy`` header's shape must fit in the bytes
    the member holds before anything is allocated for it (numpy's own reader allocates what the header says first),
    and every member is read to its end so that the zip's checksum is verified.
    """
    import zipfile
    import zlib

    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {missing_hint}")
    try:
        with zipfile.ZipFile(path) as archive:
            arrays = {}
            for info in archive.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                arrays[info.filename[:-4]] = _read_member(archive, info)
    except _NpzError as exc:
        raise error(f"{path}: {exc}") from None
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, NotImplementedError) as exc:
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


class _NpzError(ValueError):
    pass


def _read_member(archive, info):
    import math
    import tokenize

    import numpy as np
    from numpy.lib import format as npy

    name = info.filename[:-4]
    if info.file_size > _MAX_DEFLATE_RATIO * info.compress_size + 4096:
        raise _NpzError(f"{name}: claims {info.file_size} bytes from {info.compress_size} compressed")
    with archive.open(info) as member:
        major_minor = npy.read_magic(member)
        if major_minor not in ((1, 0), (2, 0)):
            raise _NpzError(f"{name}: .npy format {major_minor} is not read here")
        try:  # numpy parses the header as a Python literal; a mangled one raises tokenizer and syntax errors too
            read_header = npy.read_array_header_1_0 if major_minor == (1, 0) else npy.read_array_header_2_0
            shape, fortran, dtype = read_header(member)
        except (ValueError, TypeError, SyntaxError, tokenize.TokenError, MemoryError, RecursionError) as exc:
            raise _NpzError(f"{name}: a broken .npy header ({type(exc).__name__}: {exc})") from None
        if dtype.hasobject:
            raise _NpzError(f"{name}: holds Python objects, which are never unpickled")
        nbytes = math.prod(shape) * dtype.itemsize
        room = info.file_size - member.tell()
        if nbytes > room:
            raise _NpzError(f"{name}: the header says {shape} {dtype} ({nbytes} bytes) but only {room} bytes follow")
        data = bytearray(nbytes)
        if member.readinto(data) != nbytes:
            raise _NpzError(f"{name}: truncated")
        while member.read(_CHUNK):  # to the end, so that zipfile checks the CRC
            pass
    array = np.frombuffer(data, dtype=dtype) if nbytes else np.empty(0, dtype)
    return array.reshape(shape, order="F" if fortran else "C")
