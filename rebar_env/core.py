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

A step is one compiled call (:func:`rebar_env.kernels.advance`) for the controls' clip, the
dynamics (the operations of :meth:`MultiAgentSystem.step`), the measurement with the noise drawn
from :attr:`BatchedCore.rng`, the observations, the flags, the rewards and the episode ends: the
same numbers, bit for bit, as the numpy operations it replaced, in one call instead of about
fifty.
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
_BLOCK_BYTES = 256 * 1024
"""About the size of a block of per-step arrays (at least one row, at most 1,024)."""
_NOISE_AHEAD = 64
"""Rows of measurement noise a step draws at once (with a generator that can step back)."""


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
    current values (read-only properties). They are replaced (not mutated in place) on each step,
    so arrays a caller kept from an earlier step stay valid; treat them as read-only (copy before
    modifying). A step's arrays are views of one row of blocks of rows (about 256 KiB a block,
    allocated when the last one is full), not arrays of their own: an array kept keeps its block
    alive.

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
        self._rng = as_generator(rng)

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
        self._no_noise = np.zeros((1, 1, 1, 1))  # the kernels' noise argument without noise
        self._all_envs = np.arange(self.batch_size, dtype=np.int64)
        # The packed constants of kernels.advance (see its CF_* and CI_* positions).
        rc = self.reward_config
        a_t = np.broadcast_to(np.swapaxes(sys_.A, -1, -2), (n, 4, 4))
        b_t = np.broadcast_to(np.swapaxes(sys_.B, -1, -2), (n, 2, 4))
        c = np.broadcast_to(sys_.c, (n, 4))
        parts = (sys_.u_low, sys_.u_high, a_t, b_t, c, sys_.eps, low, high, self.goals, facets,
                 offsets)  # fmt: skip
        head = [self._goal_radius, rc.progress_weight, rc.collision_penalty, rc.control_cost]
        self._cf = np.concatenate([np.array(head)] + [f64(q).reshape(-1) for q in parts])
        head_i = [self.batch_size, n, self.n_measurements, self.n_pairs, facets.shape[0],
                  int(self._has_noise), self.max_steps, int(self.terminate_on_collision)]
        self._ci = np.concatenate(
            [np.array(head_i, dtype=np.int64), pair_i, pair_j, kernels.facet_kinds(facets)]
        )

        b = self.batch_size
        # Every step's arrays are new ones: row k of blocks of ``_pool_len`` rows, about 256 KiB
        # a block, so a step allocates nothing and arrays handed out earlier keep their values.
        m = self.n_measurements
        self._frow = kernels.float_row_layout(b, n, m)
        self._brow = kernels.bool_row_layout(b, n, self.n_pairs)
        self._f_width = sum(int(np.prod(s)) for _, s in self._frow.values())
        self._b_width = sum(int(np.prod(s)) for _, s in self._brow.values())
        noise_size = b * m * n * 4 if self._has_noise else 0
        per_step = (self._f_width + noise_size + b) * 8 + self._b_width + b * n * self.obs_dim * 4
        self._pool_len = max(1, min(1024, _BLOCK_BYTES // per_step))
        # every view of a block: (table, name, offset, size, shape)
        self._view_specs = [
            (t, name, offset, int(np.prod(shape)), shape)
            for t, layout in ((0, self._frow), (1, self._brow))
            for name, (offset, shape) in layout.items()
        ]
        self._rew_out = np.zeros(n)  # environment 0's rewards and flags of the last step
        self._flags_out = np.zeros(2 + 3 * n, dtype=bool)
        self._noise_shape = (b, m, n, 4)
        self._noise_size = noise_size
        self._k = 0
        self._new_block(first=True)
        self.rng = self._rng  # sets how a refused step steps the generator back
        self._ready = False

    # -- the blocks of per-step arrays ----------------------------------------------------------
    def _new_block(self, first: bool = False) -> None:
        """Make a new block of ``_pool_len`` rows the current one (zeros for the first, whose
        row 0 is the state before the first reset), with the views of every per-step array over
        its rows. The caller sets :attr:`_k`; the step that moves to a new block reads the last
        row of the block before (nothing is copied)."""
        rows = self._pool_len
        b, n = self.batch_size, self.n_agents
        new = np.zeros if first else np.empty  # every row is written before it is read
        frows, brows = new((rows, self._f_width)), new((rows, self._b_width), bool)
        orows = new((rows, b, n, self.obs_dim), dtype=np.float32)
        srows = new((rows, b), dtype=np.int64)
        self._frows, self._brows, self._orows, self._srows = frows, brows, orows, srows
        tables = (frows, brows)
        views = {
            name: tables[t][:, offset : offset + size].reshape(rows, *shape)
            for t, name, offset, size, shape in self._view_specs
        }
        self._views = views
        self._v_state, self._v_measured = views["state"], views["measured"]
        # the noise of each row's step, drawn ahead (rows up to _noise_to) where the generator
        # can step back (see :attr:`rng`), else one row per step
        self._noise_rows = np.empty((rows, *self._noise_shape)) if self._noise_size else None
        self._noise_to = -1
        self._kernel_args = (self._cf, self._ci, frows, brows, orows, srows, self._rew_out,
                             self._flags_out)  # fmt: skip

    def _next_row(self) -> tuple[int, tuple[NDArray[Any], ...], int]:
        """The row the next reset writes (in a new block when this one is full), the current
        row's tables ``(frows, brows, orows, srows)`` and its index."""
        prev = (self._frows, self._brows, self._orows, self._srows)
        prev_k = self._k
        k = prev_k + 1
        if k == self._pool_len:
            self._sync_rng()
            self._new_block()
            k = 0
        return k, prev, prev_k

    # -- the current per-step arrays (views of the current row: treat them as read-only) --------
    @property
    def state(self) -> NDArray[np.float64]:
        """The true joint states ``(B, N, 4)``."""
        return self._v_state[self._k]

    @property
    def measured(self) -> NDArray[np.float64]:
        """The measurements ``(B, M, N, 4)``."""
        return self._v_measured[self._k]

    @property
    def last_control(self) -> NDArray[np.float64]:
        """The clipped controls of the last step ``(B, N, 2)`` (zeros after a reset)."""
        return self._views["control"][self._k]

    @property
    def rewards(self) -> NDArray[np.float64]:
        """The rewards of the last step ``(B, N)``."""
        return self._views["rewards"][self._k]

    @property
    def goal_reached(self) -> NDArray[np.bool_]:
        """Agents within ``goal_radius`` of their goals ``(B, N)``."""
        return self._views["goal_reached"][self._k]

    @property
    def pair_collided(self) -> NDArray[np.bool_]:
        """Pairs whose relative position is in the collision set ``(B, P)``."""
        return self._views["pair_collided"][self._k]

    @property
    def collided(self) -> NDArray[np.bool_]:
        """Agents in at least one colliding pair ``(B, N)``."""
        return self._views["collided"][self._k]

    @property
    def out_of_domain(self) -> NDArray[np.bool_]:
        """Agents whose true state is outside X ``(B, N)``."""
        return self._views["out_of_domain"][self._k]

    @property
    def terminated(self) -> NDArray[np.bool_]:
        """Episodes that terminated at the last step ``(B,)``."""
        return self._views["terminated"][self._k]

    @property
    def truncated(self) -> NDArray[np.bool_]:
        """Episodes truncated at the last step ``(B,)``."""
        return self._views["truncated"][self._k]

    @property
    def steps(self) -> NDArray[np.int64]:
        """Steps taken in the current episodes ``(B,)``."""
        return self._srows[self._k]

    @property
    def _dist(self) -> NDArray[np.float64]:
        return self._views["dist"][self._k]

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
        # A new row (never mutate one: arrays handed out earlier keep their values).
        k, prev, prev_k = self._next_row()
        if mask is None:
            envs = self._all_envs
        else:  # the environments not reset keep everything of the current row
            envs = idx
            for table, old in zip((self._frows, self._brows, self._orows, self._srows), prev,
                                  strict=True):  # fmt: skip
                table[k] = old[prev_k]
        noise = self._draw_noise((count, self.n_measurements, self.n_agents, 4))
        self._kernels.restart(k, envs, np.ascontiguousarray(x0), noise, *self._kernel_args)
        self._k = k
        self._ready = True
        return self._orows[k]

    def _draw_noise(self, shape: tuple[int, ...]) -> NDArray[np.float64]:
        """Uniform ``[0, 1)`` draws for a measurement of ``shape`` (none without noise)."""
        return self.rng.random(shape) if self._has_noise else self._no_noise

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
        """:meth:`_advance` without building ``info``: writes a new row of every per-step array
        and returns the observations ``(B, N, D)``. ``u`` must be finite (the kernel refuses
        anything else with a ``ValueError``)."""
        if self._advance_row(u) < 0:
            raise ValueError("actions: NaN or infinite control")
        return self._orows[self._k]

    def _advance_row(self, u: NDArray[np.float64]) -> int:
        """One step (:func:`rebar_env.kernels.advance`) from controls ``u``, a C-contiguous
        float64 ``(B, N, 2)`` array; returns the new row, or ``-1`` (nothing changed) when a
        control is NaN or infinite. ``_rew_out`` and ``_flags_out`` then hold environment 0's
        rewards and flags."""
        prev_k = self._k
        pf, ps = self._frows, self._srows  # the current row's tables: what the step reads
        k = prev_k + 1
        if k == self._pool_len:  # a new block; refuse before making it, not after
            if not self._kernels.all_finite(u):
                return -1
            self._new_block()
            k = 0
        noise_rows = self._noise_rows
        if noise_rows is None:
            noise = self._no_noise
        elif not self._can_rewind:  # a generator that cannot step back: test before drawing
            if not self._kernels.all_finite(u):
                return -1
            noise = noise_rows[k]
            self._rng.random(out=noise)
        else:
            if k > self._noise_to:  # draw the next rows' noise at once
                end = min(k + _NOISE_AHEAD, self._pool_len)
                self._rng.random(out=noise_rows[k:end])
                self._noise_to = end - 1
            noise = noise_rows[k]
        if not self._kernels.advance(k, u, noise, *self._kernel_args, pf, ps, prev_k):
            return -1  # a refused step uses no noise: row k's draw waits for the next step
        self._k = k
        return k

    def _sync_rng(self) -> None:
        """Step the generator back over the noise drawn ahead and not used yet, so that it stands
        where drawing one row per step would have left it."""
        ahead = self._noise_to - self._k
        if ahead > 0:
            self._rng.bit_generator.advance(2**128 - ahead * self._noise_size)
            self._noise_to = self._k

    @property
    def rng(self) -> np.random.Generator:
        """The generator of starts and measurement noise.

        Steps draw their noise from it a few dozen rows ahead (one call instead of one per step)
        when it can step back (PCG64, numpy's default); reading this attribute steps it back
        over the draws not used yet, so it stands exactly where one draw per step would have
        left it. (A reference kept from earlier and drawn from between steps sees the draws
        ahead too: the noise is then as random, but not the same numbers.)
        """
        self._sync_rng()
        return self._rng

    @rng.setter
    def rng(self, value: np.random.Generator) -> None:
        self._sync_rng()  # the generator replaced (or set again) stands where it should
        self._rng = value
        # PCG64 steps back by going 2**128 - k draws forward (its period)
        self._can_rewind = isinstance(value.bit_generator, (np.random.PCG64, np.random.PCG64DXSM))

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

    def __repr__(self) -> str:
        return (
            f"BatchedCore(scenario={self.scenario.name!r}, batch_size={self.batch_size}, "
            f"n_agents={self.n_agents}, measurement={self.system.measurement!r})"
        )
