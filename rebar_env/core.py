"""The batched numpy core: ``B`` copies of a scenario with ``N`` agents each, stepped at once.

:class:`BatchedCore` is the engine under every front end: the PettingZoo parallel environment
(:class:`rebar_env.env.RebarParallelEnv`, ``B = 1``), the Gymnasium single-agent view and the fast
data-collection / vectorised-env paths of ``training``. It works on arrays only; nothing in a step
loops over agents or environments in Python.

Shapes (``B`` environments, ``N`` agents, ``D = 4 N`` the joint state size, ``P = N (N - 1) / 2``
agent pairs in :attr:`MultiAgentSystem.pairs` order)::

    state            (B, N, 4)   float64   true joint state
    measured         (B, M, N, 4) float64  measurement(s) of it; M = 1 (shared) or N (independent)
    observations     (B, N, D)   float32   what each agent's policy sees (flattened measurement)
    shared_obs       (B, D)      float32   the one shared measurement (shared model only)
    actions          (B, N, 2)             controls; clipped to U before use
    rewards          (B, N)      float64
    goal_reached     (B, N)      bool      agent within ``goal_radius`` (L2) of its goal
    pair_collided    (B, P)      bool      relative position of the pair in the collision set
    collided         (B, N)      bool      agent is part of at least one colliding pair
    out_of_domain    (B, N)      bool      agent's true state is outside X
    terminated       (B,)        bool      all goals reached (or a collision, if so configured)
    truncated        (B,)        bool      ``max_steps`` reached without termination
    steps            (B,)        int64     steps taken in the current episode

Rewards (per agent and step)::

    r = (dist_before - dist_after) - collision_penalty * collided - control_cost * |u_clipped|^2

where ``dist`` is the L2 distance of the agent's position to its goal.

Resetting is explicit: the core never auto-resets. A vectorised wrapper calls
``reset(mask=done)`` after reading the terminal observations it needs.

A step is the dynamics (:meth:`MultiAgentSystem.step`, numpy), one draw of the measurement noise
from :attr:`BatchedCore.rng`, then one compiled loop (:func:`rebar_env.kernels.step`) for the
measurement, the observations, the flags, the rewards and the episode ends: the same numbers,
bit for bit, as the numpy operations it replaced, in one call instead of about fifty.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.actions import real_controls
from rebar_env.scenarios import Scenario
from rebar_env.system import MEASUREMENT_MODELS, MultiAgentSystem

__all__ = ["BatchedCore", "RewardConfig", "as_generator"]

_POS = slice(0, 2)


def as_generator(rng: np.random.Generator | int | None) -> np.random.Generator:
    """A ``numpy.random.Generator`` from a generator, an integer seed or ``None`` (fresh entropy).

    :param rng: an existing generator (returned as is), a non-negative integer seed, or ``None``.
    :raises ValueError: any other value.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        return np.random.default_rng()
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return np.random.default_rng(int(rng))
    raise ValueError(
        f"rng: expected a numpy Generator, a non-negative int seed or None, got {rng!r}"
    )


class RewardConfig:
    """Reward weights, validated.

    :param collision_penalty: subtracted on every step an agent is in a collision (``>= 0``).
    :param control_cost: weight of ``|u|^2`` of the applied (clipped) control (``>= 0``).
    :param progress_weight: weight of the decrease in distance to the goal (``>= 0``).
    """

    __slots__ = ("collision_penalty", "control_cost", "progress_weight")

    def __init__(
        self,
        collision_penalty: float = 5.0,
        control_cost: float = 0.01,
        progress_weight: float = 1.0,
    ) -> None:
        for name, value in (
            ("collision_penalty", collision_penalty),
            ("control_cost", control_cost),
            ("progress_weight", progress_weight),
        ):
            number = isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
            if not number or not np.isfinite(value) or value < 0:
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
        self.collision_penalty = float(collision_penalty)
        self.control_cost = float(control_cost)
        self.progress_weight = float(progress_weight)

    def __repr__(self) -> str:
        return (
            f"RewardConfig(collision_penalty={self.collision_penalty}, "
            f"control_cost={self.control_cost}, progress_weight={self.progress_weight})"
        )


class BatchedCore:
    """``B`` copies of a scenario stepped together with exact linear dynamics.

    :param scenario: the scenario (system description, starts, goals, episode length).
    :param batch_size: number of independent environments ``B`` (``>= 1``).
    :param max_steps: episode length before truncation; defaults to ``scenario.max_steps``.
    :param terminate_on_collision: end an episode (``terminated``) on the first collision. By
        default collisions are only reported and penalised; episodes terminate when every agent
        is at its goal at the same step.
    :param rewards: reward weights (a :class:`RewardConfig` or a dict of its arguments).
    :param rng: generator or seed for starts and noise; :meth:`reset` can replace it.

    After :meth:`reset` and every :meth:`step` the attributes listed in the module docstring
    (``state``, ``measured``, ``goal_reached``, ``pair_collided``, ``collided``,
    ``out_of_domain``, ``terminated``, ``truncated``, ``steps``, ``last_control``) hold the
    current values. They are replaced (not mutated in place) on each step, so arrays a caller kept
    from an earlier step stay valid; treat them as read-only (copy before modifying). A step's
    arrays are slices of a block allocated every few steps (at most 64 KiB), not arrays of their
    own.

    The kernels are numba functions (:mod:`rebar_env.kernels`): the first core of a process
    imports numba and loads them (about 1 s; compiled once per machine, about 5 s, into
    ``__pycache__``).

    For speed at large ``N`` with the shared model, feed policies :attr:`shared_obs` ``(B, D)``
    rather than :attr:`observations` ``(B, N, D)`` (which repeats it ``N`` times).
    """

    def __init__(
        self,
        scenario: Scenario,
        batch_size: int = 1,
        *,
        max_steps: int | None = None,
        terminate_on_collision: bool = False,
        rewards: RewardConfig | dict[str, float] | None = None,
        rng: np.random.Generator | int | None = None,
    ) -> None:
        if not isinstance(scenario, Scenario):
            raise ValueError(f"scenario: expected a Scenario, got {type(scenario).__name__}")
        if isinstance(batch_size, bool) or int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size: need a whole number >= 1, got {batch_size!r}")
        if max_steps is None:
            max_steps = scenario.max_steps
        if isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps: need a whole number >= 1, got {max_steps!r}")
        if rewards is None:
            rewards = RewardConfig()
        elif isinstance(rewards, dict):
            rewards = RewardConfig(**rewards)
        elif not isinstance(rewards, RewardConfig):
            raise ValueError(f"rewards: expected a RewardConfig or dict, got {rewards!r}")

        self.scenario = scenario
        self.system: MultiAgentSystem = scenario.system
        self.batch_size = int(batch_size)
        self.max_steps = int(max_steps)
        self.terminate_on_collision = bool(terminate_on_collision)
        self.reward_config = rewards
        self.rng = as_generator(rng)

        sys_ = self.system
        n = sys_.n_agents
        self.n_agents = n
        self.obs_dim = sys_.joint_state_dim
        self.shared = sys_.measurement == "shared"
        assert sys_.measurement in MEASUREMENT_MODELS
        self.n_measurements = 1 if self.shared else n
        # Constants computed once.
        self.goals = scenario.goals.copy()  # (N, 2)
        self._goal_radius = float(scenario.goal_radius)
        self._pair_i, self._pair_j = sys_.pair_index
        self.n_pairs = int(self._pair_i.shape[0])
        self._H = [(float(h0), float(h1)) for h0, h1 in sys_.collision.H]  # for in_collision
        self._d = [float(v) for v in sys_.collision.d]
        self._has_noise = bool(np.any(sys_.eps > 0))
        # The compiled kernels (numba: imported here, not by ``import rebar_env``) and their
        # constants, C-contiguous and of one dtype each so that one compiled version serves.
        from rebar_env import kernels

        self._kernels = kernels

        def f64(a: ArrayLike) -> NDArray[np.float64]:
            return np.ascontiguousarray(a, dtype=np.float64)

        low, high = f64(sys_.x_low), f64(sys_.x_high)
        facets, offsets = f64(sys_.collision.H).reshape(-1, 2), f64(sys_.collision.d).reshape(-1)
        pair_i = np.ascontiguousarray(self._pair_i, dtype=np.int64)
        pair_j = np.ascontiguousarray(self._pair_j, dtype=np.int64)
        self._k_u_low, self._k_u_high = f64(sys_.u_low), f64(sys_.u_high)
        self._k_measure = (self._has_noise, f64(sys_.eps), low, high)
        self._k_flags = (f64(self.goals), self._goal_radius, low, high, pair_i, pair_j, facets,
                         offsets, kernels.facet_kinds(facets))  # fmt: skip
        self._k_step = self._k_measure + self._k_flags[:2] + self._k_flags[4:]
        self._no_noise = np.zeros((1, 1, 1, 1))  # the kernels' noise argument without noise
        self._no_obs = np.zeros((1, 1, 1), dtype=np.float32)

        b = self.batch_size
        # Every step's arrays are new ones, sliced from blocks of ``_pool_len`` steps (at most
        # 64 KiB a block; one np.empty per block instead of twelve per step).
        self._specs = (
            ((b, n, 2), np.float64),  # last_control
            ((b, self.n_measurements, n, 4), np.float64),  # measured
            ((b, n, self.obs_dim), np.float32),  # observations
            ((b, n), np.float64),  # goal distances
            ((b, n), np.bool_),  # goal_reached
            ((b, self.n_pairs), np.bool_),  # pair_collided
            ((b, n), np.bool_),  # collided
            ((b, n), np.bool_),  # out_of_domain
            ((b, n), np.float64),  # rewards
            ((b,), np.bool_),  # terminated
            ((b,), np.bool_),  # truncated
            ((b,), np.int64),  # steps
        )
        per_step = sum(int(np.prod(shape)) * np.dtype(dt).itemsize for shape, dt in self._specs)
        self._pool_len = max(1, min(64, 65536 // per_step))
        self._pool: list[NDArray[Any]] = []
        self._slot = self._pool_len  # the first step allocates a block
        self.state = np.zeros((b, n, 4))
        self.measured = np.zeros((b, self.n_measurements, n, 4))
        self.last_control = np.zeros((b, n, 2))
        self.rewards = np.zeros((b, n))
        self.goal_reached = np.zeros((b, n), dtype=bool)
        self.pair_collided = np.zeros((b, self.n_pairs), dtype=bool)
        self.collided = np.zeros((b, n), dtype=bool)
        self.out_of_domain = np.zeros((b, n), dtype=bool)
        self.terminated = np.zeros(b, dtype=bool)
        self.truncated = np.zeros(b, dtype=bool)
        self.steps = np.zeros(b, dtype=np.int64)
        self._dist = np.zeros((b, n))
        self._ready = False

    # -- observation helpers ------------------------------------------------------------------
    @property
    def observations(self) -> NDArray[np.float32]:
        """Each agent's observation ``(B, N, D)`` float32 (a fresh array).

        With the shared model every agent of an environment sees the same row.
        """
        flat = self.measured.reshape(self.batch_size, self.n_measurements, self.obs_dim)
        if self.shared:
            out = np.empty((self.batch_size, self.n_agents, self.obs_dim), dtype=np.float32)
            out[...] = flat  # broadcast over agents, cast once
            return out
        return flat.astype(np.float32)

    @property
    def shared_obs(self) -> NDArray[np.float32]:
        """The shared measurement ``(B, D)`` float32 (shared model only; a fresh array).

        :raises ValueError: with ``measurement="independent"``, where there is no single one.
        """
        if not self.shared:
            raise ValueError("measurement: 'independent' has no single shared observation")
        return self.measured.reshape(self.batch_size, self.obs_dim).astype(np.float32)

    @property
    def done(self) -> NDArray[np.bool_]:
        """``terminated | truncated``, shape ``(B,)``."""
        return self.terminated | self.truncated

    # -- measurement --------------------------------------------------------------------------
    def _measure(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``clip(x + e * eps, X)`` with ``e`` uniform in ``[-1, 1]``: ``(b, M, N, 4)`` (``e`` is
        drawn as ``rng.uniform(-1, 1)`` draws it: ``-1 + 2 rng.random()``)."""
        shape = (x.shape[0], self.n_measurements, self.n_agents, 4)
        noise = self.rng.random(shape) if self._has_noise else self._no_noise
        out = np.empty(shape)
        x = np.ascontiguousarray(x, dtype=np.float64)
        self._kernels.measure(x, noise, *self._k_measure, out, self._no_obs, False)
        return out

    # -- episode control ----------------------------------------------------------------------
    def reset(
        self,
        rng: np.random.Generator | int | None = None,
        *,
        mask: ArrayLike | None = None,
        initial_state: ArrayLike | None = None,
    ) -> NDArray[np.float32]:
        """Start new episodes and return the observations ``(B, N, D)``.

        :param rng: if given, a generator or seed that replaces :attr:`rng` (so
            ``reset(seed)`` makes everything after it reproducible, noise included).
        :param mask: ``(B,)`` bools; reset only these environments (the others keep their state,
            flags and step count). Default: all.
        :param initial_state: optional true joint states ``(N, 4)`` or ``(b, N, 4)`` for the
            environments being reset, instead of sampling the scenario's starts.
        :raises ValueError: bad mask or initial state shape / values.
        """
        if rng is not None:
            self.rng = as_generator(rng)
        b = self.batch_size
        if mask is None:
            idx = slice(None)
            count = b
        else:
            m = np.asarray(mask)
            if m.shape != (b,) or m.dtype != bool:
                raise ValueError(f"mask: expected a bool array of shape ({b},), got {m.shape}")
            idx = np.flatnonzero(m)
            count = idx.shape[0]
        if not self._ready and mask is not None and count < b:
            raise ValueError("mask: the first reset must reset every environment")
        if initial_state is None:
            x0 = self.scenario.sample_initial_states(self.rng, batch=count)
        else:
            x0 = np.asarray(initial_state, dtype=np.float64)
            try:
                x0 = np.broadcast_to(x0, (count, self.n_agents, 4)).copy()
            except ValueError:
                raise ValueError(
                    f"initial_state: expected shape ({self.n_agents}, 4) or "
                    f"({count}, {self.n_agents}, 4), got {x0.shape}"
                ) from None
            if not np.all(np.isfinite(x0)):
                raise ValueError("initial_state: contains NaN or infinite values")
        # Replace (never mutate) the per-step arrays, so arrays handed out earlier stay valid.
        names = ("last_control", "rewards", "terminated", "truncated", "steps")
        if mask is None:  # every environment: new arrays outright
            self.state, self.measured = x0, self._measure(x0)  # x0 is a new float64 array
            for name in names:
                old = getattr(self, name)
                setattr(self, name, np.zeros(old.shape, dtype=old.dtype))
        else:
            state = self.state.copy()
            state[idx] = x0
            measured = self.measured.copy()
            measured[idx] = self._measure(x0)
            self.state, self.measured = state, measured
            for name in names:
                arr = getattr(self, name).copy()
                arr[idx] = 0
                setattr(self, name, arr)
        self._dist = self._update_flags(self.state)
        self._ready = True
        return self.observations

    # -- the step -----------------------------------------------------------------------------
    def next_state(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Exact ``A x + B u + c`` for states ``(b, N, 4)`` and clipped controls ``(b, N, 2)``:
        :meth:`MultiAgentSystem.step`, the one dynamics step."""
        return self.system.step(x, u, clipped=True)

    def step(
        self, actions: ArrayLike
    ) -> tuple[
        NDArray[np.float32],
        NDArray[np.float64],
        NDArray[np.bool_],
        NDArray[np.bool_],
        dict[str, NDArray[Any]],
    ]:
        """Advance every environment one step.

        :param actions: controls ``(B, N, 2)`` (a ``(N, 2)`` array is accepted when ``B == 1``);
            values outside the control limits are clipped.
        :return: ``(observations (B, N, D), rewards (B, N), terminated (B,), truncated (B,),
            info)`` where ``info`` holds ``state``, ``goal_reached``, ``collided``,
            ``pair_collided``, ``out_of_domain``, ``cost`` (``(B, N)`` float, 1.0 where the agent
            is in a collision) and ``control`` (the clipped controls).
        :raises ValueError: wrong shape, or NaN/inf in ``actions`` (naming env and agent).
        :raises RuntimeError: :meth:`reset` was never called.

        Environments that were already done are stepped too (their flags are recomputed); it
        is up to the caller to reset them.
        """
        if not self._ready:
            raise RuntimeError("step: call reset() before step()")
        u = real_controls(actions, "actions")
        want = (self.batch_size, self.n_agents, 2)
        if u.shape != want:
            if self.batch_size == 1 and u.shape == want[1:]:
                u = u[None]
            else:
                raise ValueError(f"actions: expected shape {want}, got {u.shape}")
        if not np.isfinite(u).all():
            env, agent = np.argwhere(~np.isfinite(u).all(axis=-1))[0]
            raise ValueError(
                f"actions: NaN or infinite control for agent_{agent} (environment {env})"
            )
        return self._advance(u)

    def _advance(
        self, u: NDArray[np.float64]
    ) -> tuple[
        NDArray[np.float32],
        NDArray[np.float64],
        NDArray[np.bool_],
        NDArray[np.bool_],
        dict[str, NDArray[Any]],
    ]:
        """:meth:`step` without input checks: ``u`` is a finite float64 ``(B, N, 2)`` array."""
        obs = self._advance_arrays(u)
        return obs, self.rewards, self.terminated, self.truncated, self.info()

    def _advance_arrays(self, u: NDArray[np.float64]) -> NDArray[np.float32]:
        """:meth:`_advance` without building ``info``: updates every per-step array (each a new
        one) and returns the observations ``(B, N, D)``."""
        kernels = self._kernels
        k = self._slot
        if k == self._pool_len:
            self._pool = [np.empty((self._pool_len, *shape), dtype) for shape, dtype in self._specs]
            k = 0
        self._slot = k + 1
        uc, measured, obs, dist, goal, pc, col, ood, rew, term, trunc, steps = [
            p[k] for p in self._pool
        ]
        kernels.clip(u, self._k_u_low, self._k_u_high, uc)  # == system.clip_control(u)
        u = uc
        x = np.ascontiguousarray(self.system.step(self.state, u, clipped=True))
        shape = measured.shape
        noise = self.rng.random(shape) if self._has_noise else self._no_noise
        rc = self.reward_config
        kernels.step(x, u, noise, *self._k_step, self._dist, self.steps,
                     rc.progress_weight, rc.collision_penalty, rc.control_cost, self.max_steps,
                     self.terminate_on_collision,
                     measured, obs, dist, goal, pc, col, ood, rew, term, trunc, steps)  # fmt: skip
        self.state, self.last_control, self.measured = x, u, measured
        self.goal_reached, self.pair_collided, self.collided = goal, pc, col
        self.out_of_domain, self._dist, self.rewards, self.steps = ood, dist, rew, steps
        self.terminated, self.truncated = term, trunc
        return obs

    def info(self) -> dict[str, NDArray[Any]]:
        """The current per-step arrays (see :meth:`step`)."""
        return {
            "state": self.state,
            "goal_reached": self.goal_reached,
            "collided": self.collided,
            "pair_collided": self.pair_collided,
            "out_of_domain": self.out_of_domain,
            "cost": self.collided.astype(np.float64),
            "control": self.last_control,
        }

    # -- flags --------------------------------------------------------------------------------
    def in_collision(self, x: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Pairwise collision flags ``(b, P)`` for states ``(b, N, 4)``.

        The test of :meth:`MultiAgentSystem.in_collision`: relative position ``rel = p_j - p_i``
        in the collision polygon, ``H rel <= d`` for every facet. It is computed facet by facet
        with elementwise products (``h0 * rel_x + h1 * rel_y``, no BLAS, so no thread contention
        and no fused multiply-add) and a running AND; this is several times faster at large N than
        a matrix product and a short-axis reduction. For axis-aligned facets (boxes) the result is
        exact; otherwise it can differ from a BLAS product only within an ulp of the boundary.
        """
        pos = x[..., _POS]
        rel = pos.take(self._pair_j, axis=-2)
        rel -= pos.take(self._pair_i, axis=-2)
        rx, ry = rel[..., 0], rel[..., 1]
        out: NDArray[np.bool_] | None = None
        tmp = tmp2 = None
        for (h0, h1), dk in zip(self._H, self._d, strict=True):
            # Axis-aligned facets need no arithmetic: +-r <= d  <=>  r <= d / r >= -d (exact).
            if h1 == 0.0 and abs(h0) == 1.0:
                le = rx <= dk if h0 > 0 else rx >= -dk
            elif h0 == 0.0 and abs(h1) == 1.0:
                le = ry <= dk if h1 > 0 else ry >= -dk
            else:
                if tmp is None:
                    tmp, tmp2 = np.empty(rx.shape), np.empty(rx.shape)
                np.multiply(rx, h0, out=tmp)
                np.multiply(ry, h1, out=tmp2)
                tmp += tmp2
                le = tmp <= dk
            if out is None:
                out = le
            else:
                out &= le
        assert out is not None
        return out

    def _update_flags(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Recompute goal / collision / domain flags (new arrays); return the goal distances
        ``(B, N)`` (L2, by ``hypot``: no overflow for agents far away)."""
        b, n = x.shape[0], self.n_agents
        dist = np.empty((b, n))
        goal, col, ood = (np.empty((b, n), dtype=bool) for _ in range(3))
        pc = np.empty((b, self.n_pairs), dtype=bool)
        x = np.ascontiguousarray(x, dtype=np.float64)
        self._kernels.flags(x, *self._k_flags, dist, goal, pc, col, ood)
        self.goal_reached, self.pair_collided, self.collided = goal, pc, col
        self.out_of_domain = ood
        return dist

    def __repr__(self) -> str:
        return (
            f"BatchedCore(scenario={self.scenario.name!r}, batch_size={self.batch_size}, "
            f"n_agents={self.n_agents}, measurement={self.system.measurement!r})"
        )
