"""Policy files as the verifier reads them: ``.npz`` of ``W0, b0, W1, b1, ...``, or ``.onnx``.

The ``.npz`` format is torch ``Linear`` layout (``W`` is out x in) with ReLU between layers and
none after the last: ``u = W_L relu(... relu(W_0 y + b_0) ...) + b_L``. The control limits are
applied by the system (clipping), not by the network. The paper's released policies
(``shared/reference/rebar-policies``) are in this format. A file ending in ``.onnx`` is an ONNX
graph of ``Gemm`` (or ``MatMul`` + ``Add``) and ``Relu`` nodes, read and written by
:mod:`shield.onnx` (the optional extra ``rebar-env[onnx]``); every function here chooses the
format by the file's suffix, so every command that takes a policy file takes either.
"""

from __future__ import annotations

import io
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from rebar_env.files import atomic_write
from shield.relu import ReLUNetwork

__all__ = [
    "MAX_ARRAY_BYTES",
    "MAX_ARRAYS",
    "POLICY_SUFFIXES",
    "ReLUNetwork",
    "load_network",
    "read_npz",
    "save_network",
]

POLICY_SUFFIXES = (".npz", ".onnx")
"""The policy file formats, by suffix (``.npz`` first: it wins where both are present)."""


MAX_ARRAYS = 256
"""The most arrays a policy ``.npz`` may hold (128 layers)."""
MAX_ARRAY_BYTES = 256 * 2**20
"""The largest array of a policy ``.npz`` (256 MiB, uncompressed), checked before it is read."""


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file that is not trusted, read member by member with limits.

    Each member must be a ``.npy`` of real numbers (``float``/``int``: no complex, bool, string
    or object arrays, never unpickled), of at most :data:`MAX_ARRAY_BYTES`, with a header numpy
    reads within its own size limit; at most :data:`MAX_ARRAYS` members; the zip's CRC is checked.

    :raises ValueError: ``"<path>: not a readable .npz policy file (<reason>)"``, the member
        named: truncated, a bad CRC, empty, an ``.npy`` renamed ``.npz``, a huge header...
    """
    path = Path(path)

    def bad(reason: str) -> ValueError:
        return ValueError(f"{path}: not a readable .npz policy file ({reason})")

    try:
        with open(path, "rb") as fh:
            head = fh.read(6)
        if head == b"\x93NUMPY":
            raise bad("a single .npy array renamed .npz; save the layers with numpy.savez")
        if not head:
            raise bad("the file is empty")
        arrays: dict[str, np.ndarray] = {}
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_ARRAYS:
                raise bad(f"{len(infos)} members, at most {MAX_ARRAYS}")
            for info in infos:
                name = info.filename
                if not name.endswith(".npy"):
                    raise bad(f"member {name!r} is not an .npy array")
                if info.file_size > MAX_ARRAY_BYTES:
                    raise bad(f"member {name!r} has {info.file_size} bytes, at most "
                              f"{MAX_ARRAY_BYTES}")  # fmt: skip
                arrays[name[:-4]] = _read_npy(zf.read(info), name, bad)
    except ValueError as err:
        if str(err).startswith(f"{path}: "):
            raise
        raise bad(str(err)) from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, zlib.error, OSError,
            NotImplementedError, RuntimeError) as err:  # fmt: skip
        raise bad(f"{type(err).__name__}: {err}" if str(err) else type(err).__name__) from None
    return arrays


def _read_npy(blob: bytes, name: str, bad) -> np.ndarray:
    """One ``.npy`` member: its header (numpy's size limit), a real dtype, the exact size."""
    fh = io.BytesIO(blob)
    try:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    except ValueError as err:  # numpy's messages run over lines: keep the first
        raise bad(f"member {name!r}: {str(err).splitlines()[0]}") from None
    if dtype.hasobject or dtype.kind not in "fiu":
        raise bad(f"member {name!r} has dtype {dtype}; weights must be real numbers")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if count < 0 or count * dtype.itemsize != len(blob) - fh.tell():
        raise bad(f"member {name!r}: its header says shape {shape} of {dtype}, but it holds "
                  f"{len(blob) - fh.tell()} bytes of data")  # fmt: skip
    arr = np.frombuffer(blob, dtype=dtype, count=count, offset=fh.tell())
    return arr.reshape(shape, order="F" if fortran else "C")


def _is_onnx(path: Path) -> bool:
    return path.suffix.lower() == ".onnx"


def _check_input_dim(net: ReLUNetwork, path: Path, input_dim: int | None) -> ReLUNetwork:
    if input_dim is not None and net.input_dim != input_dim:
        raise ValueError(
            f"{path}: the policy takes {net.input_dim} inputs but the scenario's joint state has "
            f"{input_dim}"
        )
    return net


def load_network(path: str | os.PathLike, input_dim: int | None = None) -> ReLUNetwork:
    """Load a policy file: ``.npz`` (``W0, b0, ...``) or ``.onnx`` (:func:`shield.onnx.load_onnx`).

    :param path: the file; its suffix chooses the format.
    :param input_dim: if given, the input size the scenario needs (checked, error names the file).
    :raises FileNotFoundError: no such file.
    :raises ValueError: not a ReLU policy file, or the wrong input size.
    :raises shield.errors.MissingExtraError: an ``.onnx`` file without the ``onnx`` package.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy file not found: {path}")
    if _is_onnx(path):
        from shield.onnx import load_onnx

        return load_onnx(path, input_dim=input_dim)
    net = ReLUNetwork.from_arrays(read_npz(path), source=str(path))
    return _check_input_dim(net, path, input_dim)


def save_network(net: ReLUNetwork, path: str | os.PathLike) -> Path:
    """Write ``net`` atomically (temp file + rename): ``.onnx`` by :func:`shield.onnx.save_onnx`,
    anything else as ``.npz``.

    :param net: the network.
    :param path: the file; its suffix chooses the format.
    :return: the path.
    """
    if _is_onnx(Path(path)):
        from shield.onnx import save_onnx

        return save_onnx(net, path)
    return atomic_write(path, lambda tmp: np.savez(tmp, **net.arrays()), suffix=".npz")
