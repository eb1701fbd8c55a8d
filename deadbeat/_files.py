"""File helpers shared by every layer: atomic writes that never clobber, output folders."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .errors import OutputPathError

__all__ = ["write_atomic", "output_error", "prepare_output_dir"]


def output_error(path: str | os.PathLike, exc: OSError, step: str = "") -> OutputPathError:
    """The one sentence for an output ``path`` that cannot be written, from the OS error.

    Parameters
    ----------
    path : path-like
        The target the user named (never a temporary file).
    exc : OSError
    step : str, optional
        What failed, said before the system's reason.

    Examples
    --------
    >>> import errno
    >>> from deadbeat._files import output_error
    >>> str(output_error("/sys/x.json", PermissionError(errno.EACCES, "Permission denied")))
    'cannot write /sys/x.json: Permission denied'
    >>> str(output_error("/dev/null/x", NotADirectoryError(errno.ENOTDIR, "Not a directory")))
    'cannot write /dev/null/x: /dev/null is a file, not a folder'
    """
    reason = exc.strerror or str(exc)
    if isinstance(exc, NotADirectoryError):  # say which part of the path is a file
        blocker = next((p for p in Path(path).parents if p.exists() and not p.is_dir()), None)
        if blocker is not None:
            reason = f"{blocker} is a file, not a folder"
    return OutputPathError(f"cannot write {os.fspath(path)}: {step}{reason}")


def _umask() -> int:
    """The process's umask: from ``/proc/self/status`` where it is (Linux), else by
    setting it and putting it back (which other threads could see for an instant)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: str | os.PathLike, data: str | bytes, *, force: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file, then rename).

    The file gets the mode any new file of the user's gets (``0o666`` less the
    umask: ``rw-r--r--`` under the usual ``022``), not the private ``0o600``
    of the temporary file it is written as.

    Parameters
    ----------
    path : path-like
        Destination file.
    data : str or bytes
        The contents.
    force : bool, optional
        Replace an existing file. Without it an existing file is an error.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``force`` is false.
    OutputPathError
        ``path`` cannot be written (a read-only or virtual file system, no
        permission, a folder in the way); the message names ``path``, not the
        temporary file. Nothing is left behind.
    """
    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path} exists; pass --force to overwrite it")
    if path.is_dir():
        raise OutputPathError(f"cannot write {path}: it is a folder")
    mode = "wb" if isinstance(data, bytes) else "w"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(path, exc, f"its folder {path.parent} cannot be made: ") from None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise output_error(path, exc, f"no file can be created in {path.parent}: ") from None
    try:
        with os.fdopen(fd, mode) as fh:
            fh.write(data)
            fh.flush()
            os.fchmod(fh.fileno(), 0o666 & ~_umask())
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise output_error(path, exc) from None
        raise
    return path


def prepare_output_dir(path: str | os.PathLike | None, *, default_stem: str,
                       force: bool = False) -> Path:
    """The folder a report goes into: a new one, or an existing one only with ``force``.

    With ``path`` None, a new folder ``default_stem`` (or ``default_stem-2``, ...) in the
    current directory.

    Raises
    ------
    FileExistsError
        ``path`` exists, is not empty, and ``force`` is false.
    OutputPathError
        The folder cannot be made there (the message names it).

    Examples
    --------
    >>> import os, tempfile
    >>> from deadbeat._files import prepare_output_dir
    >>> with tempfile.TemporaryDirectory() as d:
    ...     first = prepare_output_dir(os.path.join(d, "report"), default_stem="report")
    ...     _ = (first / "index.html").write_text("x")
    ...     prepare_output_dir(first, default_stem="report")
    Traceback (most recent call last):
    ...
    FileExistsError: ... exists and is not empty; pass --force to write into it
    """
    if path is None:
        base = Path.cwd() / default_stem
        candidate, k = base, 1
        while candidate.exists():
            k += 1
            candidate = base.with_name(f"{default_stem}-{k}")
        try:
            candidate.mkdir(parents=True)
        except OSError as exc:
            raise output_error(candidate, exc) from None
        return candidate
    out = Path(path)
    if out.exists():
        if not out.is_dir():
            raise FileExistsError(f"{out} exists and is not a folder")
        if any(out.iterdir()) and not force:
            raise FileExistsError(f"{out} exists and is not empty; pass --force to write into it")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(out, exc) from None
    return out
