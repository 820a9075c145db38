"""The ReLU network as the verifier, the shield and the file formats see it.

:class:`ReLUNetwork` is the one typed object for a policy: weights in torch ``Linear`` layout
(``W`` is out x in) with ReLU between layers and none after the last,
``u = W_L relu(... relu(W_0 y + b_0) ...) + b_L``. Its :meth:`ReLUNetwork.sha256` is the key a
certificate records. Files are read and written by :mod:`shield.network` (``.npz``, and ``.onnx``
through :mod:`shield.onnx`).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["ReLUNetwork"]

_KEY = re.compile(r"^([Wb])(\d+)$")


@dataclass(frozen=True, eq=False)
class ReLUNetwork:
    """A feed-forward ReLU network ``u = W_L relu(... relu(W_0 y + b_0)) + b_L``.

    :param weights: ``W_0 ... W_L``, each ``(out, in)``.
    :param biases: ``b_0 ... b_L``, each ``(out,)``.
    :param source: where it was loaded from (used in error messages), if anywhere.
    """

    weights: tuple[NDArray[np.float64], ...]
    biases: tuple[NDArray[np.float64], ...]
    source: str = "<memory>"

    def __post_init__(self) -> None:
        if len(self.weights) == 0 or len(self.weights) != len(self.biases):
            raise ValueError(
                f"{self.source}: need as many biases as weights (>= 1 layer), got "
                f"{len(self.weights)} weights and {len(self.biases)} biases"
            )
        ws, bs = [], []
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            w = _real_array(w, f"{self.source}: W{k}")
            b = _real_array(b, f"{self.source}: b{k}").reshape(-1)
            if w.ndim != 2 or w.shape[0] != b.shape[0]:
                raise ValueError(
                    f"{self.source}: layer {k}: W{k} has shape {w.shape}, b{k} has {b.shape}"
                )
            if k > 0 and w.shape[1] != ws[-1].shape[0]:
                raise ValueError(
                    f"{self.source}: layer {k}: W{k} takes {w.shape[1]} inputs but layer {k - 1} "
                    f"gives {ws[-1].shape[0]}"
                )
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
                raise ValueError(f"{self.source}: layer {k} has NaN or infinite weights")
            ws.append(w)
            bs.append(b)
        object.__setattr__(self, "weights", tuple(ws))
        object.__setattr__(self, "biases", tuple(bs))

    @property
    def input_dim(self) -> int:
        """Size of the input (the joint state for the paper's policies)."""
        return int(self.weights[0].shape[1])

    @property
    def output_dim(self) -> int:
        """Size of the output (the control, 2)."""
        return int(self.weights[-1].shape[0])

    @property
    def hidden_sizes(self) -> list[int]:
        """Width of each hidden (ReLU) layer."""
        return [int(w.shape[0]) for w in self.weights[:-1]]

    def __call__(self, y: ArrayLike) -> NDArray[np.float64]:
        """Forward pass on ``(input_dim,)`` or a batch ``(..., input_dim)`` (no output clipping)."""
        return self.pre_activations(y)[-1]

    def pre_activations(self, y: ArrayLike) -> list[NDArray[np.float64]]:
        """Every layer's pre-activation ``z_k = W_k h_{k-1} + b_k`` on ``y`` (the last is the raw
        output), for ``(input_dim,)`` or a batch ``(..., input_dim)``."""
        h = np.asarray(y, dtype=np.float64)
        if h.shape[-1] != self.input_dim:
            raise ValueError(
                f"{self.source}: expects inputs of size {self.input_dim}, got shape {h.shape}"
            )
        out = []
        for w, b in zip(self.weights, self.biases, strict=True):
            out.append(h @ w.T + b)
            h = np.maximum(out[-1], 0.0)
        return out

    def sha256(self) -> str:
        """Hash of the weights (layer by layer, float64 little-endian): the certificate's key."""
        digest = hashlib.sha256()
        for w, b in zip(self.weights, self.biases, strict=True):
            for arr in (w, b):
                digest.update(str(arr.shape).encode())
                digest.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        return digest.hexdigest()

    def arrays(self) -> dict[str, NDArray[np.float64]]:
        """The ``{"W0": ..., "b0": ..., ...}`` mapping of the file format."""
        out: dict[str, NDArray[np.float64]] = {}
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            out[f"W{k}"] = w
            out[f"b{k}"] = b
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, ArrayLike], source: str = "<memory>") -> ReLUNetwork:
        """Build from a ``{"W0", "b0", ...}`` mapping; other keys are an error."""
        layers: dict[int, dict[str, ArrayLike]] = {}
        for key, value in arrays.items():
            match = _KEY.match(key)
            if match is None:
                raise ValueError(
                    f"{source}: unexpected array {key!r}; a ReLU policy holds only W0, b0, W1, "
                    "b1, ... (Linear layers with ReLU between them)"
                )
            layers.setdefault(int(match.group(2)), {})[match.group(1)] = value
        if not layers:
            raise ValueError(f"{source}: no W0/b0 arrays found")
        n = max(layers) + 1
        for k in range(n):
            missing = [name for name in ("W", "b") if name not in layers.get(k, {})]
            if missing:
                names = ", ".join(m + str(k) for m in missing)
                raise ValueError(f"{source}: layer {k} is missing {names}")
        return cls(
            tuple(layers[k]["W"] for k in range(n)),
            tuple(layers[k]["b"] for k in range(n)),
            source=source,
        )


def _real_array(value: ArrayLike, where: str) -> NDArray[np.float64]:
    """``value`` as float64, refusing what a cast would silently change: complex (the imaginary
    part dropped), bool, strings (``"1.5"`` parsed), objects."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: not a numeric array") from None
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{where}: weights must be real numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64)
