"""The shield's fast paths give exactly what the general fixed-point loop gives.

``ReferenceShield`` is the wrapper with the shield step and the info annotation of the general
path (the implementation before the fast paths: every step runs the switching loop from an empty
switched set, clips twice, evaluates the backups on one input row per network, builds the infos
key by key, passes a dict of actions to the env's ``step``). Both wrappers see the same episodes and
the same proposals, a mix that reaches every outcome (accepted, overridden, no certified option,
outside the domain), and must agree on every applied action, reward and info.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import rebar_env
from shield.runtime.wrapper import ShieldWrapper
from tests.shield.helpers import box_certificate


class ReferenceShield(ShieldWrapper):
    """The general path: the switching loop on every step, no shortcuts, and the actions handed
    to the env's own ``step`` as a dict."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._direct = False

    def _predicted_unsafe(self, nxt, in_domain=True):
        center = (nxt[self._pj, :2] - nxt[self._pi, :2])[None]
        return self._predict_hits(center)[0]  # the batched test

    def _backup_actions(self):
        measured = self._base.measurement  # every network gets its own input row
        n = self._system.n_agents
        inputs = np.broadcast_to(measured.reshape(measured.shape[0], -1), (n, n * 4))
        return self._system.clip_control(self._backup_stack(inputs))

    def _shield(self, proposed):
        system = self._system
        y = self._measurement()
        if not np.isfinite(proposed).all():
            bad = int(np.argwhere(~np.isfinite(proposed).all(axis=1))[0, 0])
            agent = self._base.possible_agents[bad]
            raise ValueError(f"actions[{agent!r}]: NaN or infinite control {proposed[bad]}")
        proposed = system.clip_control(proposed)
        certified_now = self._certified
        n = system.n_agents
        if self._outside:
            u, switched, _ = self._no_certified_option(y, proposed)
            return u, switched, "outside_domain"
        switched = np.zeros(n, dtype=bool)
        backup = None
        u = proposed
        while True:
            nxt = self._next_state(y, u)
            unsafe = self._predicted_unsafe(nxt)
            in_domain = self._predicted_in_domain(y, u, nxt)
            if not switched.any() and in_domain.all() and unsafe.any() and self._all_certified:
                # the proposal itself: the backup's reach may prove the pairs that meet an RBPOA
                unsafe = ShieldWrapper._predicted_unsafe(self, nxt, True)
            both_backup = switched[self._pi] & switched[self._pj]
            offending = unsafe & ~(both_backup & certified_now)
            leaving = ~in_domain & ~switched
            if not offending.any() and not leaving.any():
                if not in_domain.all():  # certified but leaving X: the one decision
                    if backup is None:
                        backup = self._backup_actions()
                    return self._no_certified_option(y, proposed, backup, guarded=u)
                self._next_in_domain = True
                changed = np.any(np.abs(u - proposed) > 1e-6 * (1 + np.abs(proposed)), axis=1)
                return u, switched & changed, None  # overridden: a different action
            if backup is None:
                backup = self._backup_actions()
            grown = switched | leaving
            grown[self._pi[offending]] = True
            grown[self._pj[offending]] = True
            if np.array_equal(grown, switched):
                return self._no_certified_option(y, proposed, backup)  # the one decision
            switched = grown
            u = np.where(switched[:, None], backup, proposed)

    def _annotate(self, infos, proposed, applied, switched, event):
        pairs = self.checker.pairs
        uncertified = ~self._certified
        bad = uncertified.tolist()
        per_agent = [[pairs[p] for p in mine if bad[p]] for mine in self._agent_pairs]
        shielded = self.mode == "shield" and proposed is not None
        if shielded:
            norms = np.linalg.norm(applied - proposed, axis=1).tolist()
            intervened = switched.tolist()
        for k, a in enumerate(self._base.possible_agents):
            if a not in infos:
                continue
            entry: dict[str, Any] = {
                "certified": not per_agent[k],
                "uncertified_pairs": per_agent[k],
                "outside_domain": self._outside,
                "latency_us": self._latency_us,
            }
            if shielded:
                entry.update(
                    shield_intervened=intervened[k],
                    proposed_action=proposed[k],
                    applied_action=applied[k],
                    correction_norm=norms[k],
                    event=event,
                )
            infos[a]["shield"] = entry
        return infos


def _same(x: Any, y: Any) -> bool:
    """Equal values (arrays element-wise), types and keys; ``latency_us`` is a timing."""
    if isinstance(x, dict):
        return (
            isinstance(y, dict)
            and x.keys() == y.keys()
            and all(k == "latency_us" or _same(x[k], y[k]) for k in x)
        )
    if isinstance(x, (tuple, list)):
        return type(x) is type(y) and len(x) == len(y) and all(map(_same, x, y))
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        return np.array_equal(x, y)
    return type(x) is type(y) and x == y


def _proposal(rng: np.random.Generator, env: ShieldWrapper, kind: int) -> dict:
    """Zero (accepted), toward the centre (conflicts: overrides), small or large random ones."""
    n = len(env.possible_agents)
    if kind == 0:
        u = np.zeros((n, 2))
    elif kind == 1:
        pos = env.unwrapped.true_state[:, :2]
        u = -pos / np.linalg.norm(pos, axis=1, keepdims=True) + 0.3 * rng.uniform(-1, 1, (n, 2))
    else:
        u = (0.3, 1.5)[kind - 2] * rng.uniform(-1.0, 1.0, (n, 2))
    return dict(zip(env.possible_agents, u, strict=True))


@pytest.mark.parametrize(("mode", "track_domain"), [("shield", True), ("shield", False),
                                                    ("flag", True)])  # fmt: skip
def test_fast_paths_match_the_general_loop(tmp_path, mode, track_domain):
    n = 5
    cert = box_certificate(tmp_path, n, radius=1.2)

    def make(cls):
        env = rebar_env.parallel_env("circle-swap", n_agents=n, max_steps=60)
        return cls(env, cert, mode=mode, track_domain=track_domain)

    fast, ref = make(ShieldWrapper), make(ReferenceShield)
    rng = np.random.default_rng(5)
    events: dict[Any, int] = {}
    steps = 0
    episode = 0
    while steps < 3000:
        out_f, out_r = fast.reset(seed=episode), ref.reset(seed=episode)
        assert _same(out_f, out_r)
        episode += 1
        kind = episode % 4
        while fast.agents:
            actions = _proposal(rng, fast, kind)
            out_f = fast.step({a: u.copy() for a, u in actions.items()})
            out_r = ref.step({a: u.copy() for a, u in actions.items()})
            assert _same(out_f, out_r), f"step {steps}: fast and general paths differ"
            steps += 1
            shield = out_f[4][fast.possible_agents[0]]["shield"]
            key = (shield.get("event"), shield.get("shield_intervened"), shield["certified"])
            events[key] = events.get(key, 0) + 1
        assert ref.agents == []
    if mode == "shield":
        # every outcome of the loop was reached, so each path was compared
        seen = {k[0] for k in events}
        assert None in seen and seen & {"next_step_safe", "no_safe_action"}, events
        if not track_domain:
            assert "outside_domain" in seen, events
        assert events.get((None, False, True), 0) > 100, events  # accepted as proposed
        assert events.get((None, True, True), 0) + events.get((None, True, False), 0) > 50
    else:
        assert {k[2] for k in events} == {True, False}, events


@pytest.mark.parametrize("mode", ["flag", "shield"])
def test_bad_actions_raise_the_envs_errors(tmp_path, mode):
    cert = box_certificate(tmp_path, 3, radius=1.2)
    env = ShieldWrapper(rebar_env.parallel_env("circle-swap", n_agents=3), cert, mode=mode)
    env.reset(seed=0)
    good = {a: np.zeros(2) for a in env.possible_agents}
    with pytest.raises(ValueError, match="agent_1.*NaN"):
        env.step({**good, "agent_1": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match="unknown agent"):
        env.step({**good, "agent_9": np.zeros(2)})
    with pytest.raises(ValueError, match="agent_2"):
        env.step({a: u for a, u in good.items() if a != "agent_2"})
    with pytest.raises(ValueError, match="agent_0.*shape"):
        env.step({**good, "agent_0": np.zeros(3)})
    with pytest.raises(ValueError, match="agent_2.*NaN or infinite"):
        env.step({**good, "agent_2": np.array([0.0, np.inf])})
    env.step(good)  # the failed calls did not advance the env
    assert env.unwrapped.core.steps[0] == 1
