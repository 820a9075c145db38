"""NetworkStack (the shield's backup policies, compiled layers) against each network alone."""

from __future__ import annotations

import numpy as np
import pytest

from shield.network import ReLUNetwork
from shield.runtime.stack import NetworkStack


def _random_net(rng, sizes):
    weights = tuple(rng.normal(size=(o, i)) for i, o in zip(sizes[:-1], sizes[1:], strict=True))
    biases = tuple(rng.normal(size=o) for o in sizes[1:])
    return ReLUNetwork(weights, biases)


@pytest.mark.parametrize("sizes", [(8, 10, 10, 2), (40, 20, 20, 2), (4, 3, 2)])
def test_stack_matches_each_network(sizes):
    rng = np.random.default_rng(sum(sizes))
    nets = [_random_net(rng, sizes) for _ in range(5)]
    stack = NetworkStack(nets)
    assert stack._stacked
    for _ in range(50):
        x = rng.normal(size=(5, sizes[0]))
        x[:, ::3] = 0.0  # zero inputs are skipped by the kernel: same result
        per_net = np.stack([net(x[k]) for k, net in enumerate(nets)])
        np.testing.assert_allclose(stack(x), per_net, rtol=1e-12, atol=1e-12)
        shared = stack(x[:1])  # one input row for every network
        expected = np.stack([net(x[0]) for net in nets])
        np.testing.assert_allclose(shared, expected, rtol=1e-12, atol=1e-12)
        assert np.array_equal(shared, stack(np.repeat(x[:1], 5, axis=0)))


def test_mixed_architectures_fall_back_to_one_call_each():
    rng = np.random.default_rng(3)
    nets = [_random_net(rng, (6, 4, 2)), _random_net(rng, (6, 5, 2))]
    stack = NetworkStack(nets)
    assert not stack._stacked
    x = rng.normal(size=(2, 6))
    assert np.array_equal(stack(x), np.stack([nets[0](x[0]), nets[1](x[1])]))


def test_stack_refuses_inputs_of_the_wrong_shape():
    rng = np.random.default_rng(4)
    stack = NetworkStack([_random_net(rng, (6, 4, 2)) for _ in range(3)])
    for shape in [(3, 5), (2, 6), (6,), (3, 6, 1)]:
        with pytest.raises(ValueError, match="inputs"):
            stack(np.zeros(shape))
