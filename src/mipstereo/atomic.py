"""Writing files so that a crash never leaves a half-written file under the final name.

Every writer in the project goes through :func:`atomic_path`: it hands out a temporary name in the
target's own folder (so the final :func:`os.replace` is a rename on one file system), and on
success flushes the data to disk and renames the file over the target; on failure the temporary
file is removed and the target is left as it was.
"""

from __future__ import annotations

import contextlib
import os
import re
import uuid
from collections.abc import Iterator
from pathlib import Path

import torch

__all__ = ["atomic_path", "temporary_name", "atomic_write_text", "atomic_write_bytes", "atomic_write_image",
           "write_image", "atomic_torch_save", "fsync_folder", "remove_stale_temporaries"]

# The temporary names atomic_path hands out: .STEM.PID.HEX8SUFFIX (see _temporary_name).
_TEMPORARY = re.compile(r"^\.(?P<stem>.*)\.(?P<pid>\d+)\.[0-9a-f]{8}(\.[^.]*)?$")


def temporary_name(path: str | os.PathLike) -> Path:
    """The hidden name beside ``path`` that :func:`atomic_path` writes first (``.STEM.PID.HEX8SUFFIX``),
    for writers that must create the file themselves; :func:`remove_stale_temporaries` knows it."""
    return _temporary_name(Path(path))


def _temporary_name(path: Path) -> Path:
    return path.with_name(f".{path.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}{path.suffix or '.tmp'}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, durable: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); on success move it onto ``path``.

    The caller creates the temporary file itself (not with mkstemp, whose 0600 mode would stick to
    the result), so it gets the usual permissions of the umask. ``durable=True`` also fsyncs the
    file and its folder, so that the rename survives a power cut (checkpoints).
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: folder {path.parent} does not exist")
    tmp = _temporary_name(path)
    try:
        yield tmp
        if durable:
            with open(tmp, "rb+") as stream:
                os.fsync(stream.fileno())
        os.replace(tmp, path)
    except OSError as error:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if error.errno is not None and error.filename in (None, str(tmp), os.fspath(tmp)):
            # "No space left on device" without a file, or naming the hidden temporary: name the target.
            raise OSError(error.errno, error.strerror or str(error), str(path)) from None
        raise
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    if durable:
        fsync_folder(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str, durable: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path, durable=durable) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, durable: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically; a failed write (a full disk) is an OSError naming ``path``."""
    with atomic_path(path, durable=durable) as tmp:
        _write_all(tmp, data)
    return Path(path)


def encode_image(path: str | os.PathLike, image, params: tuple[int, ...] = ()) -> bytes:
    """``image`` (BGR or single-channel, as OpenCV takes it) encoded in the format of ``path``'s suffix."""
    import cv2

    suffix = Path(path).suffix or ".png"
    ok, encoded = cv2.imencode(suffix, image, list(params))
    if not ok:
        raise ValueError(f"could not encode {path}: OpenCV cannot write a {image.dtype} {image.shape} image "
                         f"as {suffix}")
    return encoded.tobytes()


def atomic_write_image(path: str | os.PathLike, image, params: tuple[int, ...] = ()) -> Path:
    """Like ``cv2.imwrite``, atomically, and with the reason of a failed write: ``cv2.imwrite`` only returns
    False on a full disk, so the image is encoded in memory and written as an ordinary file, whose OSError
    (ENOSPC, EACCES, ...) names ``path``."""
    return atomic_write_bytes(path, encode_image(path, image, params))


def write_image(path: str | os.PathLike, image, params: tuple[int, ...] = ()) -> Path:
    """``cv2.imwrite`` with the reason of a failed write (see :func:`atomic_write_image`), not atomic: for
    files inside a folder that is itself renamed into place when complete."""
    data = encode_image(path, image, params)
    try:
        _write_all(Path(path), data)
    except OSError as error:
        if error.errno is None:
            raise
        raise OSError(error.errno, error.strerror or str(error), str(path)) from None
    return Path(path)


def _write_all(path: Path, data: bytes) -> None:
    """``data`` into a new file ``path`` with plain ``os.write`` calls, so that a full disk surfaces as ENOSPC."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_BINARY", 0), 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(descriptor, view):]
    finally:
        os.close(descriptor)


def atomic_torch_save(obj: object, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temporary file beside ``path``, fsync, then rename over ``path``.

    torch's zip writer reports a failed write (a full disk) as a RuntimeError ("[enforce fail at
    inline_container.cc:...] unexpected pos"); it is raised as an OSError naming ``path``, with
    ENOSPC when the disk has (almost) no room left."""
    try:
        with atomic_path(path, durable=True) as tmp, open(tmp, "wb") as stream:
            torch.save(obj, stream)
    except RuntimeError as error:
        raise _write_error(Path(path), error) from None
    return Path(path)


def _write_error(path: Path, error: BaseException) -> OSError:
    import errno
    import shutil

    try:
        full = shutil.disk_usage(path.parent).free < 16 * 2**20
    except OSError:
        full = False
    if full:
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    return OSError(errno.EIO, f"could not write ({str(error).splitlines()[0][:200]})", str(path))


def fsync_folder(folder: Path) -> None:
    """Make a rename inside ``folder`` durable; skipped where folders cannot be opened (Windows)."""
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files :func:`atomic_path` left in ``folder`` when a process was killed mid-write.

    A SIGKILL skips the clean-up, leaving a hidden (often 0-byte) ``.NAME.PID.HEX.png`` that a glob
    for ``*.png`` would find. Files of this process are kept. Returns the files removed.
    """
    removed = []
    for child in Path(folder).iterdir():
        match = _TEMPORARY.match(child.name)
        if match and child.is_file() and int(match["pid"]) != os.getpid():
            with contextlib.suppress(FileNotFoundError):
                child.unlink()
                removed.append(child)
    return removed
