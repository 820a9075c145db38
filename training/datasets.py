"""(observation, expert action) datasets for behavior cloning.

Two sources, both vectorised and chunked, with a tqdm progress bar:

* :func:`collect_uniform` -- states sampled uniformly in the domain X, as the paper does. The
  observation is the *measurement* ``y = clip(x + e, X)`` and the label is ``expert(y)``.
  Why the measurement and not the true state: the policy only ever sees ``y`` (in the env and in
  the verifier's model ``u = pi(Y)``), and the experts in the env act on the same ``y``. Labelling
  with ``expert(y)`` makes the target a deterministic function of the input, which an MLP can fit;
  labelling with ``expert(x)`` would instead train the policy towards ``E[expert(x) | y]``, a
  noise-smoothed expert that no agent in the env ever runs. ``label="state"`` is available for
  experiments.
* :func:`collect_rollouts` -- states visited by rollouts through :class:`rebar_env.core.
  BatchedCore`, acting with the expert (or with a learner, for DAgger: see
  :func:`training.bc.dagger`), labelled by the expert on what each agent observed.

A :class:`Dataset` stores ``obs`` as ``(M, K, D)`` float32 with ``K = 1`` when every agent sees the
same (shared) measurement and ``K = N`` with independent measurements, and ``actions`` as
``(M, N, 2)`` float32. Files are ``.npz`` with the scenario, expert, seed, sizes and sources in a
``meta`` JSON string, written atomically (temp file + rename), so an interrupted collection leaves
the previous file intact and never a partial one.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from rebar_env.scenarios import Scenario
from training.io import write_npz

__all__ = [
    "Dataset",
    "collect_rollouts",
    "collect_uniform",
    "get_expert",
    "load_dataset",
    "Policy",
]

Policy = Callable[[NDArray], NDArray]
"""A joint policy: observations ``(B, N, D)`` -> controls ``(B, N, 2)``."""

DATASET_FORMAT = "rebar-bc-dataset/1"
DEFAULT_CHUNK = 100_000


def get_expert(name: str, scenario: Scenario) -> Policy:
    """The expert ``name`` (``"rvo"``, ``"vector_field"``, or ``"default"`` for the scenario's own).

    :param name: expert name.
    :param scenario: the scenario it drives.
    :raises ValueError: unknown expert.
    """
    from rebar_env.experts import make_expert

    if name in ("default", "", None):
        name = scenario.expert
    return make_expert(name, scenario)


@dataclass
class Dataset:
    """Observations and expert labels for every agent.

    :param obs: ``(M, K, D)`` float32; agent ``i`` sees ``obs[:, 0]`` if ``K == 1`` else
        ``obs[:, i]``.
    :param actions: expert controls ``(M, N, 2)`` float32 (inside U).
    :param meta: scenario, expert, seed, sizes, sources, label convention.
    """

    obs: NDArray[np.float32]
    actions: NDArray[np.float32]
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.obs = np.asarray(self.obs, dtype=np.float32)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        if self.obs.ndim != 3 or self.actions.ndim != 3 or self.actions.shape[2] != 2:
            raise ValueError(
                f"dataset: expected obs (M, K, D) and actions (M, N, 2), got {self.obs.shape} "
                f"and {self.actions.shape}"
            )
        m, k, _ = self.obs.shape
        if self.actions.shape[0] != m or k not in (1, self.actions.shape[1]):
            raise ValueError(
                f"dataset: obs {self.obs.shape} and actions {self.actions.shape} do not match"
            )

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def n_agents(self) -> int:
        """Number of agents N."""
        return int(self.actions.shape[1])

    @property
    def obs_dim(self) -> int:
        """Observation size D (the joint state size)."""
        return int(self.obs.shape[2])

    def agent_data(self, i: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """``(observations (M, D), labels (M, 2))`` of agent ``i``.

        :param i: the agent.
        """
        if not 0 <= i < self.n_agents:
            raise ValueError(f"agent: {i} out of range for {self.n_agents} agents")
        return self.obs[:, 0 if self.obs.shape[1] == 1 else i], self.actions[:, i]

    def joint_obs(self) -> NDArray[np.float32]:
        """Observations broadcast to ``(M, N, D)`` (a view when ``K == 1``)."""
        return np.broadcast_to(self.obs, (len(self), self.n_agents, self.obs_dim))

    def concat(self, other: Dataset) -> Dataset:
        """Both datasets in one (the observation layout is widened to ``K = N`` if they differ).

        :param other: a dataset for the same scenario.
        """
        if other.n_agents != self.n_agents or other.obs_dim != self.obs_dim:
            raise ValueError("dataset: cannot concatenate datasets of different scenarios")
        a, b = self.obs, other.obs
        if a.shape[1] != b.shape[1]:
            a, b = np.asarray(self.joint_obs()), np.asarray(other.joint_obs())
        meta = dict(self.meta)
        meta["sources"] = list(self.meta.get("sources", [])) + list(other.meta.get("sources", []))
        meta["n_samples"] = len(self) + len(other)
        return Dataset(np.concatenate([a, b]), np.concatenate([self.actions, other.actions]), meta)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the ``.npz`` atomically (temp file + rename); returns the path.

        :param path: target file.
        """
        meta = {**self.meta, "format": DATASET_FORMAT, "n_samples": len(self)}
        meta.update(n_agents=self.n_agents, obs_dim=self.obs_dim, obs_layout=self.obs.shape[1])
        return write_npz(path, obs=self.obs, actions=self.actions, meta=np.array(json.dumps(meta)))


def load_dataset(path: str | os.PathLike, scenario: Scenario | None = None) -> Dataset:
    """Read a dataset file, checking it against ``scenario`` if given.

    :param path: the ``.npz``.
    :param scenario: if given, the sizes must match its agents and joint state.
    :raises FileNotFoundError: no such file.
    :raises ValueError: not a dataset file, or one for another scenario.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = {"obs", "actions", "meta"} - set(data.files)
            if missing:
                raise ValueError(f"{path}: not a dataset file (missing {sorted(missing)})")
            ds = Dataset(data["obs"], data["actions"], json.loads(str(data["meta"])))
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a readable dataset file ({err})") from None
    if scenario is not None:
        n, d = scenario.n_agents, scenario.system.joint_state_dim
        if ds.n_agents != n or ds.obs_dim != d:
            raise ValueError(
                f"{path}: dataset has {ds.n_agents} agents with {ds.obs_dim}-dim observations; "
                f"scenario {scenario.name!r} has {n} agents with {d}"
            )
        recorded = ds.meta.get("scenario")
        if recorded not in (None, scenario.name):
            raise ValueError(f"{path}: collected on {recorded!r}, not {scenario.name!r}")
    return ds


def _resolve_expert(expert: Policy | str, scenario: Scenario) -> tuple[Policy, str]:
    """The expert policy and the name to record for it (``"default"``: the scenario's)."""
    if isinstance(expert, str):
        name = scenario.expert if expert in ("default", "") else expert
        return get_expert(expert, scenario), name
    return expert, getattr(expert, "name", "custom")


def _label(expert: Policy, obs: NDArray[np.float32], n_agents: int) -> NDArray[np.float32]:
    """Expert controls ``(b, N, 2)`` for observations ``(b, K, D)``."""
    joint = np.broadcast_to(obs, (obs.shape[0], n_agents, obs.shape[2]))
    return np.asarray(expert(joint), dtype=np.float32)


def collect_uniform(
    scenario: Scenario,
    expert: Policy | str = "default",
    n_samples: int = 2_000_000,
    seed: int = 0,
    *,
    label: Literal["measurement", "state"] = "measurement",
    chunk_size: int = DEFAULT_CHUNK,
    progress: bool = True,
) -> Dataset:
    """States uniform in X, observations ``y = clip(x + e, X)``, labels ``expert(y)``.

    :param scenario: the scenario (its system gives X, the noise and the measurement model).
    :param expert: an expert callable or its name.
    :param n_samples: number of joint states M.
    :param seed: the only source of randomness (same seed, same chunk size: same data).
    :param label: ``"measurement"`` (default, see the module docstring) or ``"state"``.
    :param chunk_size: states per vectorised chunk.
    :param progress: show a tqdm bar.
    """
    if int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"n_samples: need a whole number >= 1, got {n_samples!r}")
    if label not in ("measurement", "state"):
        raise ValueError(f"label: expected 'measurement' or 'state', got {label!r}")
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size: need a whole number >= 1, got {chunk_size!r}")
    expert, expert_name = _resolve_expert(expert, scenario)
    sys_ = scenario.system
    n, d = sys_.n_agents, sys_.joint_state_dim
    k = 1 if sys_.measurement == "shared" else n
    m = int(n_samples)
    obs = np.empty((m, k, d), dtype=np.float32)
    actions = np.empty((m, n, 2), dtype=np.float32)
    rngs = [
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(-(-m // chunk_size))
    ]
    with tqdm(total=m, desc=f"collect {scenario.name}", unit="sample", disable=not progress) as bar:
        for c, start in enumerate(range(0, m, chunk_size)):
            rng = rngs[c]
            b = min(chunk_size, m - start)
            x = rng.uniform(sys_.x_low, sys_.x_high, size=(b, n, 4))
            noise = rng.uniform(-1.0, 1.0, size=(b, k, n, 4)) * sys_.eps
            y = sys_.clip_state(x[:, None] + noise).reshape(b, k, d).astype(np.float32)
            obs[start : start + b] = y
            if label == "measurement":
                actions[start : start + b] = _label(expert, y, n)
            else:
                xs = np.broadcast_to(x.reshape(b, 1, d).astype(np.float32), (b, k, d))
                actions[start : start + b] = _label(expert, xs, n)
            bar.update(b)
    meta = {
        "scenario": scenario.name,
        "expert": expert_name,
        "seed": int(seed),
        "n_samples": m,
        "chunk_size": int(chunk_size),
        "label": label,
        "measurement": sys_.measurement,
        "system_hash": sys_.content_hash(),
        "sources": [{"kind": "uniform", "n_samples": m, "seed": int(seed)}],
    }
    return Dataset(obs, actions, meta)


def collect_rollouts(
    scenario: Scenario,
    expert: Policy | str = "default",
    n_episodes: int = 100,
    seed: int = 0,
    *,
    actor: Policy | None = None,
    beta: float = 0.0,
    batch_size: int = 256,
    progress: bool = True,
) -> Dataset:
    """States visited by rollouts, labelled by the expert on each agent's observation.

    :param scenario: the scenario.
    :param expert: the labelling expert (callable or name).
    :param n_episodes: episodes to run (in batches through the batched core).
    :param seed: seeds starts, noise and the expert/actor mixing.
    :param actor: who acts; ``None`` means the expert (plain expert rollouts). DAgger passes the
        learner here.
    :param beta: with an ``actor``, probability that an environment is driven by the expert
        instead for a whole episode (DAgger's mixing, ``beta_i``).
    :param batch_size: environments stepped together.
    :param progress: show a tqdm bar.
    """
    from rebar_env.core import BatchedCore

    if int(n_episodes) != n_episodes or n_episodes < 1:
        raise ValueError(f"n_episodes: need a whole number >= 1, got {n_episodes!r}")
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta: must be in [0, 1], got {beta!r}")
    expert, expert_name = _resolve_expert(expert, scenario)
    sys_ = scenario.system
    n, d = sys_.n_agents, sys_.joint_state_dim
    shared = sys_.measurement == "shared"
    rng = np.random.default_rng(seed)
    obs_chunks: list[NDArray[np.float32]] = []
    act_chunks: list[NDArray[np.float32]] = []
    total = int(n_episodes)
    with tqdm(
        total=total, desc=f"rollouts {scenario.name}", unit="ep", disable=not progress
    ) as bar:
        done_eps = 0
        while done_eps < total:
            b = min(batch_size, total - done_eps)
            core = BatchedCore(scenario, b, rng=int(rng.integers(2**63)))
            obs = core.reset()
            use_expert = np.ones(b, dtype=bool) if actor is None else rng.random(b) < beta
            alive = np.ones(b, dtype=bool)
            for _ in range(core.max_steps):
                labels = np.asarray(expert(obs), dtype=np.float32)
                if actor is None:
                    u = labels
                else:
                    u = np.asarray(actor(obs), dtype=np.float64)
                    u[use_expert] = labels[use_expert]
                o = obs[alive][:, :1] if shared else obs[alive]
                obs_chunks.append(o.reshape(-1, 1 if shared else n, d))
                act_chunks.append(labels[alive])
                obs, _, term, trunc, _ = core.step(u)
                alive &= ~(term | trunc)
                if not alive.any():
                    break
            done_eps += b
            bar.update(b)
    obs_all = np.concatenate(obs_chunks)
    act_all = np.concatenate(act_chunks)
    kind = "expert-rollouts" if actor is None else "dagger"
    meta = {
        "scenario": scenario.name,
        "expert": expert_name,
        "seed": int(seed),
        "n_samples": int(obs_all.shape[0]),
        "label": "measurement",
        "measurement": sys_.measurement,
        "system_hash": sys_.content_hash(),
        "sources": [
            {
                "kind": kind,
                "n_episodes": total,
                "n_samples": int(obs_all.shape[0]),
                "seed": int(seed),
                "beta": float(beta),
            }
        ],
    }
    return Dataset(obs_all, act_all, meta)
