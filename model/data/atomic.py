"""Writing files and folders so that a reader, or a process killed half-way, never sees half of one.

Everything the project writes that another process may read while it is written (checkpoints, QA
files, nuScenes tables, results folders, caches) goes through these three: a file is written to a
temporary sibling and renamed over the old one; a folder is filled in a temporary sibling
(:func:`staging_dir`) and swapped in whole (:func:`swap_dir`). Renames within one folder are atomic
on POSIX file systems, which is why every temporary lives beside its target.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        # mkstemp creates 0600; give the file the mode a plain open() would (0666 minus the umask).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def staging_dir(target: Path) -> Iterator[Path]:
    """A fresh temporary folder beside ``target`` to fill; removed on exit unless it was swapped in."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def swap_dir(filled: Path, target: Path) -> None:
    """Put the finished folder ``filled`` (a sibling of ``target``) in ``target``'s place.

    An existing ``target`` is first renamed aside and deleted after, so at every moment ``target`` is
    either the old folder or the new one. The caller checks that an existing ``target`` is its own to
    replace."""
    if not target.exists():
        os.replace(filled, target)
        return
    old = target.with_name(f".{target.name}.old-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)  # left by a process of the same pid killed mid-swap
    os.replace(target, old)
    os.replace(filled, target)
    shutil.rmtree(old, ignore_errors=True)
