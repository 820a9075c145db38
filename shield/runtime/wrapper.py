"""The runtime shield: a PettingZoo parallel wrapper that flags or overrides actions.

``ShieldWrapper(env, certificate, mode="flag" | "shield", backup=None, horizon=None)``

What is guaranteed (assuming the true joint state stays in the domain X of the certificate, the
measurement noise stays within the system's ``eps``, and the backup policies are exactly the
certified ones; the wrapper checks their hashes):

* When the certificate is **verified safe** (every pair's RBPOA lies inside its collision set),
  the verified policies never collide from a non-colliding start (the paper's Lemma 1 and 2).
* In ``flag`` mode: after any step at which a pair is certified (its uncertainty set misses its
  RBPOAs of steps ``1..horizon``), that pair does not collide at the next step, if every agent
  runs its verified policy.
* In ``shield`` mode (post-posed, the simplex idea), every step ends in one of four ways, named
  by ``info[agent]["shield"]["event"]``:

  ``None`` (a *guarded* step)
      The proposed actions are accepted only if, for every pair, the exactly predicted set of next
      relative positions (linear dynamics, the measurement-noise box of the current state, the
      known actions) misses the collision set and the pair's RBPOAs of steps ``1..horizon`` (a
      ``horizon``-step certificate: the backup then has ``horizon`` steps of certified safety from
      the next state), and every agent's predicted next state stays in X. With ``exact_reach``
      and ``horizon`` 1, at a certified state, a pair whose predicted box meets the RBPOA (not
      the collision set) is accepted too when an exact MILP over the predicted box of every
      agent's next state proves that the backup cannot collide from any state of it at the step
      after
      (:class:`~shield.runtime.reach.BackupReach`, ``exact_reach``): the same guarantee, asked of
      the box instead of all of X. Otherwise the agents
      of each offending pair (and each agent that would leave X) switch to their backup actions,
      and the check is repeated, growing the switched set to a fixed point; a pair whose two
      agents both run the backup is accepted when it is certified now. **The next step is
      collision-free.**
  ``"next_step_safe"``
      No certified option is left (a pair offends even with every agent on backup). The wrapper
      does not hand control to the backup blindly: it applies, among the proposal, the backup's
      actions and the max-margin joint action over U (:mod:`shield.runtime.emergency`, an exact
      MILP), one whose predicted next relative-position boxes miss every collision set,
      preferring one that keeps every agent in X, then the proposal. **The next step is
      collision-free** (nothing is claimed beyond it).
  ``"no_safe_action"``
      No certified option, and no candidate is predicted collision-free: the search's bound
      says no joint action in U keeps every pair's predicted box out of its collision set. The
      action of largest margin is applied. **Whenever some joint action is sure to avoid
      collision at the next step, the applied one is**: this event only happens when none is.
  ``"outside_domain"``
      The true state is not known to be in X (the measurement does not prove it and no earlier
      prediction does): nothing is guaranteed; the same decision is made on the measurement's
      box, as a best effort.
  ``"stopping_plan"`` (only with ``stopping_plan=True``)
      With stopping plans (:mod:`shield.runtime.plan`), every applied action is the first of a
      *stopping plan*: a sequence of joint actions after which every agent is at rest, such that
      no pair can collide along it nor at rest, for every true state in a set-membership
      estimate of the state (the previous estimate pushed through the dynamics, intersected
      with the measurement's noise box). A guarded step stays one when its action passes; where
      the decision above overrode the proposal or could not vouch for it, the proposal itself is
      applied if applying it and then braking is a safe stopping plan and it keeps every agent's
      next-state box in X (the certificate's domain); else that decision if it
      passes; else the first action of the plan closest to the proposal (a small MILP), or the
      rest of the last step's plan. Those steps are ``"stopping_plan"`` (the plan's guarantee
      replaces the weaker ones above). A learner is therefore overridden only where its own
      action, followed by braking, could end in a collision, or would leave X.
      **Once a step has a plan, every later step has one, and no pair collides** (the rest of a
      plan is a plan from the next estimate); guarded steps keep their own guarantee too. It
      needs the noise to leave the rest velocity known (positions-only noise, or single
      integrators: every shipped scenario) and holds up to the margins of
      :mod:`shield.runtime.plan`.

The domain: the true state is known to be in X when the measurement's noise box lies in X, or
(``track_domain``) when the previous step's exact next-state prediction did, or (``trust_start``)
at the start of an episode from the env's own starts (which are clipped to X; a start given in
``reset(options={"initial_state": ...})`` is checked against X instead); otherwise pairs are
reported ``outside_domain`` and nothing is certified.

What goes into ``info[agent]["shield"]``: ``certified`` (all pairs of the agent certified this
step), ``uncertified_pairs``, ``outside_domain``, ``latency_us`` (the check), and in shield mode
``shield_intervened``, ``proposed_action``, ``applied_action``, ``correction_norm``, ``event``.
``info[agent]["cost"]`` keeps the env's collision cost. The final info of an episode adds
``shield_episode`` totals (steps, interventions, certified steps, one count per event).

That is the default ``info_format="nested"``. ``info_format="flat"`` writes the same facts as one
key per field into ``info[agent]`` instead (``shield_certified``, ``shield_event`` as an integer
code, ``shield_episode_interventions``, ...): numbers, bools and fixed-shape arrays only, the
same keys and dtypes on every step, reset included, in both modes, for libraries that stack
infos into tensors (:mod:`shield.runtime.infos`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pettingzoo.utils.wrappers import BaseParallelWrapper

from rebar_env.actions import as_controls, nonfinite_error
from rebar_env.system import POSITION, MultiAgentSystem
from rebar_env.unrolled import control_gatherer
from shield.certificate import PairSets, check_policies, load_policies, open_certificate
from shield.errors import InputError
from shield.network import ReLUNetwork
from shield.runtime.emergency import SAFE_MARGIN, EmergencySearch
from shield.runtime.infos import EPISODE_TOTALS, INFO_FORMATS, event_code, write_flat
from shield.runtime.online import OnlineChecker
from shield.runtime.plan import KEEP_MARGIN, PLAN_MARGIN, StoppingPlanner, brake_gain
from shield.runtime.reach import BackupReach
from shield.runtime.stack import NetworkStack

__all__ = ["EVENTS", "INFO_FORMATS", "MODES", "ShieldWrapper"]

MODES = ("flag", "shield")
LOOK_AHEAD = 3
"""Steps of the look ahead of the decision without a certified option (:meth:`ShieldWrapper.
_escapes`; ``circle-swap`` N = 4 with a good backup, the greedy learner's collisions: 83% without
it, 55% / 46% / 44% with 1 / 2 / 3 steps)."""
ESCAPE_CANDIDATES = 6
"""The best safe candidates tried by the look ahead, in order."""
EVENTS = ("next_step_safe", "no_safe_action", "outside_domain", "stopping_plan")
"""The values of ``info[agent]["shield"]["event"]`` other than ``None`` (module docstring)."""
RBPOA_COLOR = (255, 150, 0, 70)
UNCERTIFIED_COLOR = (220, 30, 30, 110)


class ShieldWrapper(BaseParallelWrapper):
    """Flag or override actions of a :class:`rebar_env.env.RebarParallelEnv` with a certificate.

    :param env: the parallel environment (a ``RebarParallelEnv`` or a wrapper around one).
    :param certificate: a :class:`shield.certificate.Certificate` or a path to one.
    :param mode: ``"flag"`` (pass actions through, report) or ``"shield"`` (override unsafe ones).
    :param backup: the verified policies, one :class:`ReLUNetwork` per agent; by default loaded
        from the paths recorded in the certificate (:func:`shield.certificate.load_policies`).
        Their hashes must match the certificate.
    :param horizon: ``tau``, the steps ahead to certify (``1..`` the certificate's steps;
        default 1): the check of the current state and the acceptance of a proposal use the
        RBPOAs of steps ``1..tau`` (a larger ``tau`` certifies further ahead and fewer states).
    :param intervention_penalty: subtracted from an agent's reward on steps it was overridden.
    :param backend: online check backend, ``"exact"`` or ``"highs"``.
    :param assume_in_domain: passed to the online check (trust that the true state is in X).
    :param track_domain: carry the proof that the true state is in X from step to step: when the
        exact prediction of the next state (the noise box of the current measurement pushed
        through the dynamics with the applied actions) lies in X, the next state is in X, so the
        next check needs no margin from the boundary (sound).
    :param trust_start: take the start of an episode to be in X: the env's own starts are
        clipped to X (a start given in the reset options is checked against X instead). Off:
        the first measurement's noise box must lie inside X.
    :param info_format: ``"nested"`` (default: ``info[agent]["shield"]``, a dict with ``None``
        and string events and lists of pairs) or ``"flat"`` (``shield_*`` keys in
        ``info[agent]``, numbers, bools and fixed-shape arrays, the same on every step; for
        libraries that stack infos, :mod:`shield.runtime.infos`).
    :param exact_reach: with ``horizon`` 1, accept a proposal whose predicted box meets an RBPOA
        when the backup's own reach from that box is proved collision-free (an exact MILP per
        pair, :class:`~shield.runtime.reach.BackupReach`; 0.1 to 1 s each on a loaded 2-core
        machine, only at certified states whose proposal the RBPOA test refuses: a random or
        greedy learner on ``rvo-pair-si`` runs 15-26x fewer steps per second with it). Off (the
        default): the RBPOA test alone, decided in microseconds.
    :param stopping_plan: apply only actions after which every agent can still come to rest
        without a collision, for every true state in a set-membership estimate of the state
        (:mod:`shield.runtime.plan`): the proposal whenever its own braking plan is safe and it
        keeps every agent in X, else
        the certificate's decision when it passes, else the first action of the stopping plan
        closest to the proposal (a small MILP) or of the last step's plan. From a start that has
        a plan, no pair collides (module docstring, ``"stopping_plan"``). Off by default.
    :param plan_horizon: the actions of a stopping plan (``stopping_plan``).
    :raises ValueError: the certificate's system, measurement model or policy hashes do not match.
    """

    def __init__(
        self,
        env: Any,
        certificate: Any,
        mode: str = "flag",
        backup: Sequence[ReLUNetwork] | None = None,
        horizon: int | None = None,
        intervention_penalty: float = 0.0,
        backend: str = "exact",
        assume_in_domain: bool = False,
        track_domain: bool = True,
        trust_start: bool = True,
        info_format: str = "nested",
        exact_reach: bool = False,
        stopping_plan: bool = False,
        plan_horizon: int = 4,
    ) -> None:
        super().__init__(env)

        if mode not in MODES:
            raise InputError("mode", f"expected one of {MODES}, got {mode!r}")
        if info_format not in INFO_FORMATS:
            raise InputError(
                "info_format", f"expected one of {INFO_FORMATS}, got {info_format!r}"
            )
        self.info_format = info_format
        base = env.unwrapped
        self._base = base
        self._direct = env is base  # the env itself: controls go to it as an array
        system: MultiAgentSystem = base.system
        cert = open_certificate(certificate, system)
        self.certificate = cert
        self.mode = mode
        self.backend = backend
        self.assume_in_domain = bool(assume_in_domain)
        self.track_domain = bool(track_domain)
        self.trust_start = bool(trust_start)
        self.intervention_penalty = float(intervention_penalty)
        if not cert.complete:
            missing = sorted(set(system.pairs) - set(cert.pairs))
            raise InputError("certificate", f"incomplete, pairs {missing[:5]} are not verified")
        self.checker = OnlineChecker.from_certificate(cert)
        n_steps = self.checker.n_steps
        self.horizon = 1 if horizon is None else int(horizon)
        if not 1 <= self.horizon <= n_steps:
            raise InputError("horizon", f"the certificate covers 1..{n_steps} steps, got {horizon}")
        self.backup = list(backup) if backup is not None else load_policies(cert)
        check_policies(cert, self.backup)
        self._backup_stack = NetworkStack(self.backup)
        self._backup_stacked = self._backup_stack.stacked
        # The shield's prediction test: the collision set, then the RBPOAs of steps 1..horizon
        # (a proposal whose predicted box misses all of them leaves the backup `horizon` steps of
        # certified safety)
        collision = (-system.collision.H, -system.collision.d)
        tau = self.horizon
        self._predict = OnlineChecker(
            system,
            [
                PairSets(sets.agents, (collision[0], *sets.directions[:tau]),
                         (collision[1], *sets.offsets[:tau]), (False, *sets.empty[:tau]))
                for sets in cert.pair_sets()
            ],
        )  # fmt: skip
        self._system = system
        self._pi = np.array([p[0] for p in self.checker.pairs])
        self._pj = np.array([p[1] for p in self.checker.pairs])
        a_pos = np.abs(system.A[:, POSITION, :])  # (N, 2, 4)
        growth = np.einsum("nij,nj->ni", a_pos, system.eps)  # next-position radius per agent
        self._next_radius = growth[self._pi] + growth[self._pj]
        self._next_state_radius = np.einsum("nij,nj->ni", np.abs(system.A), system.eps)
        self._known_in_domain = False
        self._predict_hits = self._predict.box_tester(self._next_radius, steps=tau + 1)
        self._collision_hits = self._predict.box_tester(self._next_radius, steps=1)
        self._emergency = EmergencySearch(system)
        # the same search k steps further (the look ahead): from a predicted state whose box is
        # the noise box pushed k steps through the dynamics (the radius |A|^k eps)
        self._emergency_ahead = []
        radius = system.eps
        for _ in range(LOOK_AHEAD):
            radius = np.einsum("nij,nj->ni", np.abs(system.A), radius)
            self._emergency_ahead.append(EmergencySearch(dataclasses.replace(system, eps=radius)))
        # the backup's own one-step reach from the predicted box (an exact MILP per pair), where
        # the box meets an RBPOA but not the collision set; one step: used with horizon 1 only
        self._reach = (
            BackupReach(system, self.backup) if exact_reach and self.horizon == 1 else None
        )
        self._brake_gain = brake_gain(system)  # the braking law (:meth:`_brake`)
        planning = stopping_plan and mode == "shield"  # flag mode decides nothing
        self._planner = StoppingPlanner(system, plan_horizon) if planning else None
        self._plan: NDArray | None = None  # the current stopping plan, (H, N, 2)
        self._no_switch = np.zeros(system.n_agents, dtype=bool)
        self._no_switch.flags.writeable = False
        self._agent_pairs = [
            [p for p, pair in enumerate(self.checker.pairs) if k in pair]
            for k in range(system.n_agents)
        ]
        pairs = self.checker.pairs
        self._agent_pair_tuples = [tuple(pairs[p] for p in mine) for mine in self._agent_pairs]
        self._agents = list(base.possible_agents)  # fixed for the env's lifetime
        self._gather = control_gatherer(self._agents)  # the env's common path, written out
        self._zero_norms = [0.0] * system.n_agents
        self._no_switch_list = [False] * system.n_agents
        self._u_low, self._u_high = system.u_low, system.u_high
        self._domain_sign = np.array([-1.0, 1.0])[:, None, None]  # (2, 1, 1)
        self._domain_bound = np.stack([-system.x_low, system.x_high])  # (2, N, 4)
        # the accept path's compiled kernel (runtime.kernels.proposal_clear): C-contiguous arrays
        from shield.runtime.kernels import proposal_clear

        self._proposal_clear = proposal_clear
        f64 = np.ascontiguousarray
        n = system.n_agents
        self._clear_args = (
            f64(system.A, dtype=np.float64), f64(system.B, dtype=np.float64),
            f64(system.c, dtype=np.float64),
            f64(np.broadcast_to(system.u_low, (n, 2)), dtype=np.float64),
            f64(np.broadcast_to(system.u_high, (n, 2)), dtype=np.float64),
            f64(self._next_state_radius, dtype=np.float64),
            f64(-system.x_low, dtype=np.float64), f64(system.x_high, dtype=np.float64),
            self._pi.astype(np.int64), self._pj.astype(np.int64),
            self._predict_hits.dirs, self._predict_hits.threshold,
            self._predict_hits.steps, self._predict_hits.n_facets,
        )  # fmt: skip
        self._totals: dict[str, float] = {}
        self._last_totals: dict[str, float] = dict.fromkeys(EPISODE_TOTALS, 0)
        self._certified: NDArray[np.bool_] | None = None  # per pair, for the current state
        self._outside = False

    # -- PettingZoo API -----------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        if self._totals.get("steps"):  # the episode before this reset, for the flat form
            self._last_totals = dict(self._totals)
        self._totals = {
            "steps": 0,
            "interventions": 0,
            "agent_interventions": 0,
            "certified_steps": 0,
            **dict.fromkeys(EVENTS, 0),
            "collisions": 0,
        }
        # The start: the env's own starts lie in X (they are clipped to it), so with trust_start
        # the true state is known to be in X; a start given in the options is checked; otherwise
        # the first measurement must prove it.
        start = None if not options else options.get("initial_state")
        if start is not None:
            x0 = np.asarray(start, dtype=np.float64).reshape(self._system.x_low.shape)
            self._known_in_domain = bool(self._system.in_domain(x0).all())
        else:
            self._known_in_domain = self.trust_start
        if self._planner is not None:
            self._planner.box.reset(self._base.measurement)
            self._plan = None
        self._observe()
        return obs, self._annotate(infos, proposed=None, applied=None, switched=None, event=None)

    def step(self, actions: dict[str, Any]):
        agents = self._agents
        proposed = np.empty((len(agents), 2))  # fresh: its rows go into the infos
        if not self._gather(actions, proposed):  # not the common case: the env's one check
            proposed = as_controls(actions, agents)  # (naming the agent)
        elif not np.isfinite(proposed).all():
            raise nonfinite_error(proposed, agents)
        applied, switched, event = proposed, self._no_switch, None
        # Wrapping the env itself, with the episode running, the applied array goes to the env
        # without a dict round trip (the proposals are checked above); else the env's ``step``.
        direct = self._direct and bool(self._base.agents)
        if self.mode == "shield":
            applied, switched, event = self._shield(proposed)
            if self._planner is not None:
                applied, switched, event = self._keep_plan(proposed, applied, switched, event)
            if not direct:
                actions = dict(zip(agents, applied, strict=True))  # the rows of ``applied``
        # The true state is in X now (proved by the measurement or by the last prediction); if
        # the exact prediction of the next state with the applied actions stays in X, it will be
        # in X then too, whatever the next measurement looks like.
        if self._outside:  # the measurement does not bound the true state: nothing to predict
            next_in_domain = False
        else:
            if self.mode != "shield" or event is not None:  # else _shield's prediction holds
                # shield mode applies controls in U (clipped proposals or backups): no 2nd clip
                nxt = self._next_state(self._measurement(), applied, clipped=self.mode == "shield")
                self._next_in_domain = self._all_in_domain(nxt)
            next_in_domain = self._next_in_domain
        if direct:
            obs, rewards, terms, truncs, infos = self._base.step_array(applied[None])
        else:
            obs, rewards, terms, truncs, infos = self.env.step(actions)
        self._known_in_domain = next_in_domain and self.track_domain
        if self._planner is not None:
            self._planner.box.update(applied, self._base.measurement)  # in U: shield mode
        t = self._totals
        t["steps"] += 1
        if switched is not self._no_switch and switched.any():
            if self.intervention_penalty:
                for k, a in enumerate(agents):
                    if switched[k] and a in rewards:
                        rewards[a] -= self.intervention_penalty
            t["interventions"] += 1
            t["agent_interventions"] += int(switched.sum())
        if event is not None:
            t[event] += 1
        t["collisions"] += bool(self._base.pair_collisions.any())
        self._observe()
        infos = self._annotate(infos, proposed, applied, switched, event)
        if not self.env.agents and self.info_format == "nested":  # the episode ended
            for a in infos:
                infos[a]["shield_episode"] = dict(t)
        return obs, rewards, terms, truncs, infos

    @property
    def certified_pairs(self) -> NDArray[np.bool_]:
        """Per pair (in :attr:`MultiAgentSystem.pairs` order), whether the current uncertain state
        is certified for it: ``(P,)`` bool, a copy (``False`` everywhere before ``reset``)."""
        if self._certified is None:
            return np.zeros(len(self.checker.pairs), dtype=bool)
        return self._certified.copy()

    @property
    def outside_domain(self) -> bool:
        """The current measurement does not prove the true state is in X (nothing certified)."""
        return bool(self._outside)

    def render(self):
        base = self.env.unwrapped
        renderer = getattr(base, "renderer", None)
        if renderer is not None and self._certified is not None:
            state = base.true_state
            polygons, highlighted = [], []
            for p, (i, j) in enumerate(self.checker.pairs):
                poly = self.certificate.pair(i, j).polygons[0]
                uncertified = not bool(self._certified[p])
                if poly is not None:
                    color = UNCERTIFIED_COLOR if uncertified else RBPOA_COLOR
                    polygons.append((poly.vertices + state[i, POSITION], color))
                if uncertified:
                    highlighted.append((i, j))
            renderer.set_overlay(polygons=polygons, highlighted_pairs=highlighted)
        return self.env.render()

    # -- the check ----------------------------------------------------------------------------
    def _measurement(self) -> NDArray[np.float64]:
        """The float64 measurement used for the check (agent 0's under independent noise)."""
        return self._base.measurement[0]  # a view: the env replaces, never mutates, its arrays

    def _observe(self) -> None:
        start = time.perf_counter()
        y = self._measurement()
        trust = self.assume_in_domain or self._known_in_domain
        if self.backend == "exact":
            self._certified, self._outside = self.checker.check_one(
                y, steps=self.horizon, assume_in_domain=trust
            )
        else:
            result = self.checker.check(
                y, steps=self.horizon, backend=self.backend, assume_in_domain=trust
            )
            self._certified = result.certified[0]
            self._outside = bool(result.outside_domain[0].any())
        self._latency_us = 1e6 * (time.perf_counter() - start)
        self._all_certified = bool(np.logical_and.reduce(self._certified))
        t = self._totals
        t["certified_steps"] = t.get("certified_steps", 0) + self._all_certified

    def _backup_actions(self) -> NDArray[np.float64]:
        measured = self._base.measurement  # (M, N, 4): M = 1 shared, N independent
        inputs = measured.reshape(measured.shape[0], -1)
        if not self._backup_stacked:  # one call per network: one input row each
            inputs = np.broadcast_to(inputs, (self._system.n_agents, inputs.shape[1]))
        # stacked layers broadcast a shared (1, N*4) measurement over the agents themselves
        u = np.minimum(self._backup_stack(inputs), self._u_high)  # == system.clip_control
        return np.maximum(u, self._u_low, out=u)

    def _next_state(self, y: NDArray, u: NDArray, clipped: bool = False) -> NDArray[np.float64]:
        """``A y + B clip(u) + c`` for every agent (:meth:`MultiAgentSystem.step`): the centre of
        the next-state box.

        :param clipped: ``u`` is already in U (skips the clip).
        """
        return self._system.step(y, u, clipped=clipped)

    def _predicted_in_domain(self, y: NDArray, u: NDArray, nxt=None) -> NDArray[np.bool_]:
        """Per agent: the exact next-state box (noise of ``y`` propagated) lies inside X."""
        if nxt is None:
            nxt = self._next_state(y, u)
        return np.all(
            (nxt - self._next_state_radius >= self._system.x_low)
            & (nxt + self._next_state_radius <= self._system.x_high),
            axis=1,
        )

    def _all_in_domain(self, nxt: NDArray) -> bool:
        """:meth:`_predicted_in_domain` ``.all()`` in one comparison: ``nxt - r >= x_low`` is
        ``-nxt + r <= -x_low`` exactly (IEEE negation is exact), so both bounds are one test of
        ``[-nxt, nxt] + r`` against ``[-x_low, x_high]``."""
        both = nxt * self._domain_sign
        both += self._next_state_radius
        return bool(np.logical_and.reduce(both <= self._domain_bound, axis=None))

    def _pair_centers(self, nxt: NDArray) -> NDArray[np.float64]:
        """``p_j - p_i`` of every pair, ``(P, 2)`` (the checker's pairs are the system's, in
        order: the certificate is complete)."""
        return self._system.relative_positions(nxt)

    def _predicted_unsafe(self, nxt: NDArray, in_domain: bool = True) -> NDArray[np.bool_]:
        """Pairs whose predicted next relative-position box meets the collision set, or meets an
        RBPOA of steps ``1..horizon`` and is not proved clear by the backup's own reach from the
        predicted box of every agent's next state (:class:`~shield.runtime.reach.BackupReach`,
        ``horizon`` 1, the box in X).

        :param nxt: the next state of the measured state, ``(N, 4)``; the radius covers the noise.
        :param in_domain: every agent's predicted next-state box lies in X.
        """
        centers = self._pair_centers(nxt)
        unsafe = self._predict_hits(centers)
        if self._reach is None or not in_domain or not unsafe.any():
            return unsafe
        only_rbpoa = unsafe & ~self._collision_hits(centers)
        if only_rbpoa.any():
            # the predicted box, widened for the rounding of nxt, within X (the unwidened box is
            # in X: the true next state is taken to be in X, as by ``track_domain``)
            pad = self._next_state_radius + 1e-9 * (1.0 + np.abs(nxt))
            sys_ = self._system
            lo = np.maximum(nxt - pad, sys_.x_low)
            hi = np.minimum(nxt + pad, sys_.x_high)
            cleared = self._reach.clear(lo, hi, pairs=np.nonzero(only_rbpoa)[0])
            unsafe = unsafe & ~cleared
        return unsafe

    def _shield(self, proposed: NDArray) -> tuple[NDArray, NDArray[np.bool_], str | None]:
        """The applied actions, the switched agents and the event for the learner's ``proposed``.

        The first pass of the fixed point (nothing switched yet) is done here; the usual outcome,
        nothing offends, returns at once without the backup policies. Otherwise
        :meth:`_switch` grows the switched set from that first pass.
        """
        y = self._measurement()
        if self._outside:
            # The measurement no longer bounds the true state: nothing is guaranteed; the same
            # decision as without a certified option, on the measurement's box (best effort).
            u, switched, _ = self._no_certified_option(y, self._system.clip_control(proposed))
            return u, switched, "outside_domain"
        u, nxt = np.empty_like(proposed), np.empty_like(y)
        # u = clip(proposed, U) (== system.clip_control), nxt = A y + B u + c, and whether every
        # pair's predicted box misses its sets and every agent's next-state box stays in X (a
        # learner's action that would leave X is refused too: the certificate and the next
        # step's prediction only hold inside X), in one compiled loop
        if self._proposal_clear(proposed, y, *self._clear_args, u, nxt):
            self._next_in_domain = True
            return u, self._no_switch, None
        in_domain = self._predicted_in_domain(y, u, nxt)
        # where the state is certified, the alternative to a refused proposal is the backup: the
        # backup's own reach from the proposal's predicted box may prove what the RBPOAs do not
        # (elsewhere the proposal is applied anyway when it is predicted collision-free)
        unsafe = self._predicted_unsafe(nxt, self._all_certified and in_domain.all())
        if not unsafe.any() and in_domain.all():  # the backup's reach proved every pair
            self._next_in_domain = True
            return u, self._no_switch, None
        return self._switch(y, u, unsafe, in_domain)

    def _switch(
        self, y: NDArray, proposed: NDArray, unsafe: NDArray[np.bool_], in_domain: NDArray[np.bool_]
    ) -> tuple[NDArray, NDArray[np.bool_], str | None]:
        """Grow the set of agents on backup to a fixed point, from the first pass's refusal.

        :param proposed: the clipped proposals; ``unsafe`` and ``in_domain`` their prediction.
        """
        n = self._system.n_agents
        certified_now = self._certified
        switched = np.zeros(n, dtype=bool)
        backup = self._backup_actions()
        u = proposed
        while True:
            both_backup = switched[self._pi] & switched[self._pj]
            offending = unsafe & ~(both_backup & certified_now)
            leaving = ~in_domain & ~switched
            if not offending.any() and not leaving.any():
                if not in_domain.all():
                    # certified, but a backup action leaves X (after which nothing can be
                    # certified): an action that stays in X and is sure to avoid collision at
                    # the next step is preferred, if there is one
                    return self._no_certified_option(y, proposed, backup, guarded=u)
                self._next_in_domain = True
                # an agent switched to a backup action equal to its proposal is not overridden
                return u, switched & _differs(u, proposed), None
            grown = switched | leaving
            grown[self._pi[offending]] = True
            grown[self._pj[offending]] = True
            if np.array_equal(grown, switched):
                return self._no_certified_option(y, proposed, backup)
            switched = grown
            u = np.where(switched[:, None], backup, proposed)
            nxt = self._next_state(y, u, clipped=True)  # backup and proposals are in U
            unsafe = self._predict_hits(self._pair_centers(nxt))
            in_domain = self._predicted_in_domain(y, u, nxt)

    def _no_certified_option(
        self,
        y: NDArray,
        proposed: NDArray,
        backup: NDArray | None = None,
        guarded: NDArray | None = None,
    ) -> tuple[NDArray, NDArray[np.bool_], str | None]:
        """The decision when no certified option is left that keeps every agent in X (module
        docstring).

        The candidates are the (clipped) proposal, the backup's actions, every mix of the two
        (some agents on backup; up to 6 agents), every agent braking (:meth:`_brake`), the
        max-margin joint action of :class:`~shield.runtime.emergency.EmergencySearch` (first
        with every agent's next-state box kept in X, then without) and, if given, the
        ``guarded`` action of the switching (certified, but leaving X). A candidate is *safe*
        when its predicted next relative-position boxes miss every collision set (the same
        conservative test as the accept path); among the safe ones, those that also keep every
        agent in X come first, then the guarded action, then the proposal, then one whose next
        state is certified for the backup (its predicted boxes miss the RBPOAs: a step back into
        the certified region), then the larger margin; and of the best six safe candidates in X
        in that order, the first that does not lead into a trap within :data:`LOOK_AHEAD` steps
        (:meth:`_escapes`) is preferred, if there is one. With no safe
        candidate, the one of largest margin is applied and the event is ``"no_safe_action"``;
        otherwise ``"next_step_safe"`` (``None`` when the guarded action is chosen).

        :param proposed: the clipped proposals ``(N, 2)``.
        :param backup: the backup's actions, if already computed.
        :param guarded: the switching's certified action, if it leaves X.
        :return: the applied actions, the agents whose action is not their proposal, the event.
        """
        em = self._emergency
        backup = self._backup_actions() if backup is None else backup

        def judge(u: NDArray) -> tuple[bool, bool, bool, float]:
            nxt = self._next_state(y, u, clipped=True)
            centers = self._pair_centers(nxt)
            safe = not self._collision_hits(centers).any()
            in_x = bool(self._predicted_in_domain(y, u, nxt).all())
            # the next state certified for the backup (its box misses the RBPOAs too)
            ahead = safe and in_x and not self._predict_hits(centers).any()
            return safe, in_x, ahead, float(np.min(em.margins(y, u)))

        # (action, is the guarded one, is the proposal): the proposal, the backup, every mix of
        # the two (up to 6 agents), everyone braking, and the searches' max-margin actions
        cands = [(proposed, False, True), (backup, False, False), (self._brake(y), False, False)]
        n = self._system.n_agents
        if n <= 6:
            for mask in range(1, 2**n - 1):
                pick = np.array([(mask >> k) & 1 for k in range(n)], dtype=bool)
                cands.append((np.where(pick[:, None], backup, proposed), False, False))
        if guarded is not None:
            cands.append((guarded, True, False))
        for stay in (True, False):
            found = em.best(y, stay_in_domain=stay)
            if found is not None:
                cands.append((found.u, False, False))
            scored = [(judge(u), is_guarded, is_prop, u) for u, is_guarded, is_prop in cands]
            # safe first, then in X, the guarded action, the proposal, a certified next state,
            # the margin
            order = sorted(scored, key=lambda c: (c[0][0], c[0][1], c[1], c[2], c[0][2], c[0][3]),
                           reverse=True)  # fmt: skip
            best = order[0]
            # then a look further ahead (a preference: nothing is claimed for it): the first of
            # the best safe candidates in X that does not lead into a trap (:meth:`_escapes`)
            for c in order[:ESCAPE_CANDIDATES]:
                (safe_c, in_x_c, _, _), _, _, u_c = c
                if not (safe_c and in_x_c):
                    break
                if self._escapes(y, u_c):
                    best = c
                    break
            (safe, in_x, _, _), chose_guarded, _, u = best
            if safe and in_x:
                break
        if chose_guarded:  # certified: the backup keeps its guarantee, X is left
            self._next_in_domain = False
            return u, _differs(u, proposed), None
        return u, _differs(u, proposed), "next_step_safe" if safe else "no_safe_action"

    def _escapes(self, y: NDArray, u: NDArray, depth: int = 0) -> bool:
        """Whether ``u`` does not lead into a trap within :data:`LOOK_AHEAD` steps: from its
        predicted next state, the max-margin search finds a joint action whose predicted boxes
        (the noise box pushed ``depth + 1`` steps) miss every collision set (checked on its
        margins), and from that action's predicted state again, and so on. A heuristic over the
        predicted states, not a guarantee (later decisions are made on later measurements)."""
        if depth >= len(self._emergency_ahead):
            return True
        ahead = self._emergency_ahead[depth]
        nxt = self._next_state(y, u, clipped=True)
        found = ahead.best(nxt)
        if found is None or float(np.min(ahead.margins(nxt, found.u))) <= SAFE_MARGIN:
            return False
        return self._escapes(nxt, found.u, depth + 1)

    def _keep_plan(
        self, proposed: NDArray, u: NDArray, switched: NDArray[np.bool_], event: str | None
    ) -> tuple[NDArray, NDArray[np.bool_], str | None]:
        """The stopping-plan test of the decision ``u`` (``stopping_plan``, module docstring).

        Where the decision overrode the proposal (or was not a guarded step), the proposal is
        applied when applying it and then braking is a safe stopping plan from the estimate and
        every agent's next-state box stays in X.
        Otherwise ``u`` is kept when its braking plan is safe; otherwise the plan of the MILP
        closest to the proposal is used, or the rest of the last step's plan; the first action
        of the plan is applied. With no plan at all, ``u`` stays (and so does its event).

        :return: the applied actions, the switched agents, the event (``"stopping_plan"`` when a
            plan decides a step the certificate's guarded path did not).
        """
        planner = self._planner
        proposed = self._system.clip_control(proposed)
        lo, hi = planner.box.lo, planner.box.hi
        if event is not None or (switched is not self._no_switch and switched.any()):
            # the decision overrode the proposal or could not vouch for it: the proposal itself
            # is applied when its own stopping plan is safe and it keeps every agent in X (the
            # certificate's domain, which the decision keeps the agents in)
            candidate, margin = planner.braking(lo, hi, proposed)
            if margin > PLAN_MARGIN and planner.stays_in_domain(lo, hi, proposed):
                self._plan = candidate
                return proposed, self._no_switch, "stopping_plan"
        candidate, margin = planner.braking(lo, hi, u)
        if margin > PLAN_MARGIN:
            self._plan = candidate
            return u, switched, event if event is None else "stopping_plan"
        plan = planner.solve(lo, hi, proposed)
        if plan is None or not planner.margin(lo, hi, plan) > PLAN_MARGIN:
            plan = None
            if self._plan is not None:
                tail = planner.shift(self._plan)
                if planner.margin(lo, hi, tail) > KEEP_MARGIN:
                    plan = tail
        self._plan = plan
        if plan is None:
            return u, switched, event
        applied = plan[0].copy()
        return applied, _differs(applied, proposed), "stopping_plan"

    def _brake(self, y: NDArray) -> NDArray[np.float64]:
        """The joint action that brings every agent's next velocity closest to 0 (least squares
        of ``A_v y + B_v u + c_v = 0``), clipped to U; 0 for single integrators."""
        sys_ = self._system
        drift = np.einsum("nij,nj->ni", sys_.A[:, 2:4, :], y) + sys_.c[:, 2:4]
        return sys_.clip_control(-np.einsum("nij,nj->ni", self._brake_gain, drift))

    def _annotate(self, infos, proposed, applied, switched, event):
        """Add ``info[agent]["shield"]`` (fresh dicts and lists every step) to the env's infos."""
        if self.info_format == "flat":
            return self._annotate_flat(infos, proposed, applied, switched, event)
        if self._all_certified:
            per_agent = [[] for _ in self._agent_pairs]
        elif self._outside:  # nothing is certified outside the domain: every agent's pairs
            per_agent = [list(mine) for mine in self._agent_pair_tuples]
        else:
            pairs = self.checker.pairs
            bad = (~self._certified).tolist()
            per_agent = [[pairs[p] for p in mine if bad[p]] for mine in self._agent_pairs]
        outside, latency = self._outside, self._latency_us
        if self.mode != "shield" or proposed is None:
            for a, mine in zip(self._agents, per_agent, strict=True):
                info = infos.get(a)
                if info is not None:
                    info["shield"] = {
                        "certified": not mine,
                        "uncertified_pairs": mine,
                        "outside_domain": outside,
                        "latency_us": latency,
                    }
            return infos
        diff = applied - proposed
        if switched is self._no_switch and not diff.any():  # accepted as proposed (unclipped)
            norms, flags = self._zero_norms, self._no_switch_list  # == the general values
        else:
            diff *= diff
            norms = np.sqrt(np.add.reduce(diff, axis=1)).tolist()  # == np.linalg.norm(., axis=1)
            flags = switched.tolist()
        rows = zip(self._agents, per_agent, flags, proposed, applied, norms, strict=True)
        for a, mine, intervened, prop, app, norm in rows:
            info = infos.get(a)
            if info is not None:
                info["shield"] = {
                    "certified": not mine,
                    "uncertified_pairs": mine,
                    "outside_domain": outside,
                    "latency_us": latency,
                    "shield_intervened": intervened,
                    "proposed_action": prop,
                    "applied_action": app,
                    "correction_norm": norm,
                    "event": event,
                }
        return infos


    def _annotate_flat(self, infos, proposed, applied, switched, event):
        """Add the flat ``shield_*`` keys (:mod:`shield.runtime.infos`) to the env's infos."""
        n = self._system.n_agents
        bad = np.ones(len(self._pi), dtype=bool) if self._outside else ~self._certified
        uncertified = np.zeros((n, n), dtype=bool)
        uncertified[self._pi, self._pj] = bad
        uncertified[self._pj, self._pi] = bad
        if proposed is None or self.mode != "shield":  # reset, or flag mode: no decision
            if proposed is None:  # no actions yet
                proposed = np.zeros((n, 2))
            applied = proposed  # flag mode passes the actions on
            code, flags, norms = 0, self._no_switch_list, self._zero_norms
        else:
            code = event_code(event)
            flags = switched.tolist() if switched is not self._no_switch else self._no_switch_list
            norms = np.linalg.norm(applied - proposed, axis=1).tolist()
        return write_flat(
            infos, self._agents, uncertified, bool(self._outside), float(self._latency_us),
            flags, code, norms, proposed, applied, self._totals, self._last_totals,
        )  # fmt: skip


def _differs(u: NDArray, proposed: NDArray) -> NDArray[np.bool_]:
    """Per agent, whether the applied action is not the proposal: more than ``1e-6 (1 + |u|)``
    apart (the backup's actions on the float64 measurement and a policy's on its float32
    observation differ by rounding when they are the same policy)."""
    return np.any(np.abs(u - proposed) > 1e-6 * (1.0 + np.abs(proposed)), axis=1)
