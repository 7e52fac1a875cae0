"""Atomic file writes: a file is either its old self or its whole new self, never half-written.

The package's file writers (stores, labelled transitions, run configs, reward reports, annotated datasets,
release .pth exports, calibrations) go through :func:`atomic_path`: it hands out a temporary name in the
target's own folder (so the final rename stays on one file system), renames it onto the target when the
block ends cleanly, and removes it when the block raises, leaving the old file untouched. The new file gets
the permissions a plain ``open(path, "w")`` would give it (the replaced file's, else 0o666 less the umask),
not ``mkstemp``'s private 0o600. (A model folder is written whole into a temporary folder and swapped into
place by ``export.py``.) Ground floor: imports nothing of the package.
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import tempfile
from typing import Any, Callable, Iterator


def _umask() -> int:
    """The process's umask, read without changing it where Linux tells it (/proc), else set and restored."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_mode(directory: bool = False) -> int:
    """The mode ``open(path, 'w')`` (``os.mkdir`` for a directory) gives a new file: 0o666 (0o777) less the umask;
    for temporary files and folders (0o600 / 0o700) renamed into place."""
    return (0o777 if directory else 0o666) & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[str]:
    """Yield a temporary path beside ``path``; on a clean exit it replaces ``path``, on an error it is removed.

    ``suffix`` (default: ``path``'s own extension) ends the temporary name, for libraries that choose a
    format by extension. The folder is created if missing.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=os.path.splitext(path)[1] if suffix is None else suffix,
                               dir=folder)
    os.close(fd)
    try:
        # the replaced file's mode, else open()'s; a writer that sets its own (shutil.copy2) still can
        os.chmod(tmp, stat.S_IMODE(os.stat(path).st_mode) if os.path.exists(path) else default_mode())
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_atomic(path: str | os.PathLike, write: Callable[[str], Any], suffix: str | None = None) -> None:
    """``write(tmp)`` fills a temporary file, which then replaces ``path`` (see :func:`atomic_path`)."""
    with atomic_path(path, suffix) as tmp:
        write(tmp)


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int | None = 2, sort_keys: bool = True,
                      default: Callable[[Any], Any] | None = None, ensure_ascii: bool = True,
                      newline: bool = True) -> None:
    """``obj`` as JSON into ``path`` atomically (``json.dump``'s options; ``newline`` ends the file with one)."""
    with atomic_path(path, ".json") as tmp:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=indent, sort_keys=sort_keys, default=default, ensure_ascii=ensure_ascii)
            if newline:
                f.write("\n")
