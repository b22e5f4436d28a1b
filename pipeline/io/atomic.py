"""Atomic writes: a file or folder appears at its final path whole, or not at all.

Everything is written to a temporary sibling (same folder, so the same file system) with a unique
name, then renamed into place; on any error the temporary is removed, so nothing half-written is
ever left behind. What is created gets the permissions the process's umask gives (``0o666`` or
``0o777`` less the umask), as a plain ``open`` or ``mkdir`` would, not the private ``0o600`` /
``0o700`` of :mod:`tempfile`; secrets ask for ``0o600`` explicitly. An existing output is replaced
only when the caller allows it, and never when it is or holds the current folder or an input.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from pipeline.errors import OutputExists

__all__ = ["atomic_dir", "atomic_file", "output_path", "read_or_create_secret", "umask", "write_bytes_atomic", "write_text_atomic"]


def umask() -> int:
    """The process's umask, read without changing it (Linux's /proc; elsewhere set and restored)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def output_path(out: str | os.PathLike, *, overwrite: bool = True, protect: Sequence[str | os.PathLike] = ()) -> Path:
    """``out`` made absolute with ``..`` resolved (its parent is then really beside it), checked.

    An existing ``out`` needs ``overwrite``; even then a folder that is or holds the current working
    directory or one of ``protect`` (the inputs) is refused, since replacing it would delete them
    (:class:`pipeline.errors.OutputExists`).
    """
    given = out
    out = Path(os.path.abspath(out))
    if not out.exists() and not out.is_symlink():
        return out
    if not overwrite:
        raise OutputExists(given)
    target = os.path.realpath(out)
    held = [(os.getcwd(), "the current folder")] + [(p, f"the input {p}") for p in protect]
    for path, what in held:
        path = os.path.realpath(path)
        if path == target or path.startswith(target.rstrip(os.sep) + os.sep):
            raise OutputExists(given, holds=what)
    return out


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, *, mode: int | None = None, overwrite: bool = True,
                protect: Sequence[str | os.PathLike] = ()) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; renamed to ``path`` when the block ends without error.

    ``mode``: the file's permissions (default: ``0o666`` less the umask). ``overwrite``,
    ``protect``: what an existing ``path`` may be replaced by (:func:`output_path`).
    """
    path = output_path(path, overwrite=overwrite, protect=protect)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, (0o666 & ~umask()) if mode is None else mode)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, overwrite: bool = True,
               protect: Sequence[str | os.PathLike] = ()) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path``; it replaces ``path`` when the block ends without error.

    ``path`` is normalised first (``keep/x/..`` is ``keep``), so the temporary folder is never made
    inside the folder it replaces; an existing ``path`` is replaced only as :func:`output_path`
    allows, and removed just before the rename (a folder cannot be renamed over a full one).
    """
    path = output_path(path, overwrite=overwrite, protect=protect)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~umask())
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
        tmp.rename(path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_text_atomic(path: str | os.PathLike, text: str, *, mode: int | None = None) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_file(path, mode=mode) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, mode: int | None = None) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_file(path, mode=mode) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def read_or_create_secret(path: str | os.PathLike, make: Callable[[], str]) -> str:
    """The secret kept in ``path`` (owner-only, ``0o600``), made with ``make()`` the first time.

    Two processes starting at once agree: the first rename wins (``os.link`` refuses to replace an
    existing file), and both read what it wrote.
    """
    path = Path(path)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)  # 0o600
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(make())
            with contextlib.suppress(FileExistsError):
                os.link(name, path)
        finally:
            os.unlink(name)
    return path.read_text(encoding="utf-8").strip()
