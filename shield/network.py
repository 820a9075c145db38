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

import os
from pathlib import Path

import numpy as np

from rebar_env.files import atomic_write
from shield.relu import ReLUNetwork

__all__ = ["POLICY_SUFFIXES", "ReLUNetwork", "load_network", "save_network"]

POLICY_SUFFIXES = (".npz", ".onnx")
"""The policy file formats, by suffix (``.npz`` first: it wins where both are present)."""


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
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable .npz policy file ({err})") from None
    net = ReLUNetwork.from_arrays(arrays, source=str(path))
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
