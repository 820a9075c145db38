"""Atomic file writes (temp file in the same directory + ``os.replace``) for JSON and ``.npz``.

An interrupted run never leaves a half-written file behind: readers see the previous complete
version or the new one.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rebar_env.files import atomic_write

__all__ = ["write_json", "write_npz", "to_jsonable"]


def to_jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays and paths inside ``value`` to plain JSON types."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def _atomic(path: Path, suffix: str, write) -> Path:
    return atomic_write(path, write, suffix=suffix)


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``data`` as indented JSON, atomically; returns the path.

    :param path: the target file.
    :param data: anything :func:`to_jsonable` can convert.
    """

    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            json.dump(to_jsonable(data), fh, indent=2, sort_keys=False)
            fh.write("\n")

    return _atomic(Path(path), ".json", write)


def write_npz(path: str | os.PathLike, compressed: bool = False, **arrays: Any) -> Path:
    """Write arrays to ``path`` (``.npz``) atomically; returns the path.

    :param path: the target file (should end in ``.npz``).
    :param compressed: use ``np.savez_compressed``.
    :param arrays: the named arrays.
    """
    saver = np.savez_compressed if compressed else np.savez

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            saver(fh, **arrays)

    return _atomic(Path(path), ".npz", write)
