"""One way to write a file atomically: a temporary file beside it, then ``os.replace``.

A reader never sees half a file, and an interrupted job leaves the previous complete version.
Files get the usual permissions (``0o666`` less the umask), not ``mkstemp``'s private ``0o600``.
Every package writes its artefacts (policies, datasets, certificates, figures, GIFs) through
:func:`atomic_write`.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable[[str], object], suffix: str = "") -> Path:
    """Create ``path`` atomically: ``write(tmp)`` fills a temporary file that then replaces it.

    :param path: the target; its folder is created if needed.
    :param write: called with the temporary file's name (a string); writes the content there.
    :param suffix: the temporary file's ending, for writers that choose a format by it
        (``".npz"``, ``".png"``, ``".gif"``); defaults to the target's own suffix.
    :return: the target path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.", suffix=suffix or path.suffix or ".tmp"
    )
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
