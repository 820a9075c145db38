"""The hyper-parameters of behavior cloning and PPO, one dataclass each, with a docstring per field.

They live here, apart from the algorithms (:mod:`training.bc`, :mod:`training.rl`, which import
torch and Stable-Baselines3), so the ``rebar`` CLI can show their defaults in ``--help`` without
loading either. Both are re-exported by their algorithm's module.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["BCConfig", "RLConfig"]


@dataclass
class BCConfig:
    """Behavior-cloning hyper-parameters."""

    hidden_sizes: list[int] | None = None
    """Width of each hidden ReLU layer; ``None``: [10, 10] for two agents, [20, 20] otherwise."""
    shared: bool = False
    """Train one network for all agents on ego-centric inputs instead of one per agent."""
    epochs: int = 60
    """Maximum passes over the training split."""
    batch_size: int = 2048
    """Minibatch size."""
    lr: float = 3e-3
    """Adam learning rate."""
    weight_decay: float = 1e-6
    """Adam weight decay (L2)."""
    val_fraction: float = 0.1
    """Share of the samples held out for validation (and early stopping)."""
    patience: int = 8
    """Stop after this many epochs without a validation improvement."""
    lr_patience: int = 3
    """Halve the learning rate after this many epochs without improvement."""
    min_rel_improvement: float = 1e-3
    """A validation loss counts as better if it is below ``best * (1 - this)``."""
    steps_per_epoch: int | None = None
    """Cap on minibatches per epoch (``None``: the whole training split)."""
    seed: int = 0
    """Seed for the split, the initialisation and the minibatch order."""
    threads: int | None = 1
    """torch CPU threads (``None`` leaves torch's default)."""
    progress: bool = True
    """Show tqdm progress bars with the losses."""
    verifiable: bool = False
    """Train for verification (Xiao et al., ICLR 2019): add the ReLU-stability and L1 terms
    below, then prune near-zero weights and fine-tune with them held at zero. Off: plain MSE."""
    stability_weight: float = 0.03
    """Weight of the ReLU-stability term ``mean(-tanh(1 + l * u))`` over the hidden neurons'
    interval pre-activation bounds ``[l, u]`` on boxes of measured states (``verifiable``)."""
    stability_boxes: int = 64
    """Boxes per minibatch for the stability term: each around a training state, half-width
    ``stability_box_fraction`` of the domain's half-width plus the noise radius (the inputs the
    verifier sees within the measurement noise of a state); the verifier's own box of each pair
    (the measured states that can reach the collision set in one step) is always added."""
    stability_box_fraction: float = 0.02
    """Half-width of a stability box as a share of the domain's half-width, per component."""
    l1_weight: float = 1e-4
    """Weight of the L1 norm of the weights (standardised inputs), summed (``verifiable``)."""
    prune_fraction: float = 0.3
    """Share of the weights (all layers together, smallest magnitude first) set to exactly zero
    after training (``verifiable``; 0: no pruning)."""
    finetune_epochs: int = 5
    """Epochs of fine-tuning after pruning, the pruned weights held at zero (``verifiable``)."""
    stabilise_tolerance: float = 0.1
    """The last tightening pass (``verifiable``, not ``shared``): the neurons still unstable
    under the verifier's own bounds are moved, cheapest first, to one side of zero by their bias
    (the output layer refitted by least squares), each kept while its agent's validation MSE
    stays within ``1 + stabilise_tolerance`` of the MSE before the pass
    (:func:`training.stability.stabilise_neurons`); 0: no pass."""
    count_binaries: bool = True
    """At the end, count the binaries the verifier will need per pair (one LP bound tightening
    per pair, :func:`training.stability.verifier_binaries`); recorded in the sidecars."""


@dataclass
class RLConfig:
    """PPO hyper-parameters (SB3 names where they exist)."""

    total_timesteps: int = 200_000
    """Environment steps summed over all slots."""
    n_envs: int = 16
    """Batched environments; SB3 sees ``n_envs * N`` slots."""
    pi: list[int] = field(default_factory=lambda: [20, 20])
    """Hidden sizes of the actor (ReLU)."""
    vf: list[int] = field(default_factory=lambda: [64, 64])
    """Hidden sizes of the critic (ReLU)."""
    n_steps: int = 128
    """Rollout length per slot between updates."""
    batch_size: int = 256
    """PPO minibatch size."""
    n_epochs: int = 10
    """PPO epochs per update."""
    learning_rate: float = 3e-4
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    ent_coef: float = 0.0
    """Entropy bonus."""
    log_std_init: float = -0.5
    """Initial log standard deviation of the Gaussian actor."""
    seed: int = 0
    """Seed for torch, numpy and the environments."""
    ego: bool = True
    """Ego-centric observations (needed for parameter sharing under a shared measurement)."""
    device: str = "cpu"
    """torch device."""
    progress: bool = True
    """SB3's progress bar (tqdm/rich)."""
