"""Several ReLU networks evaluated at once: the runtime shield's backup policies in one call."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shield.network import ReLUNetwork

__all__ = ["NetworkStack"]


class NetworkStack:
    """Several networks evaluated at once: ``(N, D)`` inputs (one per network) to ``(N, out)``.

    Networks of one architecture are stacked into ``(N, in, out)`` arrays and run with one
    compiled loop (:func:`shield.runtime.kernels.stacked_forward`); mixed architectures fall back to
    one call each.

    :param networks: the networks, e.g. one policy per agent.
    """

    def __init__(self, networks: list[ReLUNetwork] | tuple[ReLUNetwork, ...]) -> None:
        self.networks = list(networks)
        if not self.networks:
            raise ValueError("networks: need at least one")
        shapes = {tuple(w.shape for w in net.weights) for net in self.networks}
        self._stacked = len(shapes) == 1
        if self.stacked:
            from shield.runtime.kernels import stacked_forward  # numba: imported when first used

            self._forward = stacked_forward
            depth = len(self.networks[0].weights)
            self._w_t = tuple(
                np.ascontiguousarray(np.stack([n.weights[k].T for n in self.networks]), np.float64)
                for k in range(depth)
            )
            self._b = tuple(
                np.ascontiguousarray(np.stack([n.biases[k] for n in self.networks]), np.float64)
                for k in range(depth)
            )

    @property
    def stacked(self) -> bool:
        """Whether the networks share one architecture and run as one compiled stack; only then
        does a ``(1, D)`` input row broadcast over every network (see :meth:`__call__`)."""
        return self._stacked

    def __call__(self, inputs: ArrayLike) -> NDArray[np.float64]:
        """Network ``k`` applied to ``inputs[k]``; ``inputs`` is ``(N, D)``, or ``(1, D)`` for one
        input row shared by every network (stacked networks only)."""
        x = np.asarray(inputs, dtype=np.float64)
        if not self._stacked:
            return np.stack([net(x[k]) for k, net in enumerate(self.networks)])
        n_nets, n_in = self._w_t[0].shape[:2]
        if x.ndim != 2 or x.shape[1] != n_in or x.shape[0] not in (1, n_nets):
            # the compiled layers do not check their indices
            raise ValueError(f"inputs: expected ({n_nets}, {n_in}) or (1, {n_in}), got {x.shape}")
        return self._forward(np.ascontiguousarray(x), self._w_t, self._b)
