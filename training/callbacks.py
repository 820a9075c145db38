"""SB3 callbacks: the runtime shield's statistics in PPO's log."""

from __future__ import annotations

import warnings
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from training.episodes import EVENTS

__all__ = ["ShieldStatsCallback"]


class ShieldStatsCallback(BaseCallback):
    """Log the shield's statistics under ``shield/...`` once per PPO rollout.

    Reads the ``shield_env`` entries that :class:`training.vec_env.ShieldedVecEnv` puts in the
    first slot of each
    env and records, over the env-steps of the rollout, ``shield/intervention_rate`` (env-steps
    with any agent overridden), ``shield/agent_intervention_rate``, ``shield/certified_fraction``
    (env-steps taken from a state with every pair certified), ``shield/event_<name>`` counts,
    ``shield/collisions_after_guarded`` (collisions after a step whose event was ``None``: 0 when
    the guarantees hold), ``shield/collision_rate`` (env-steps ending in a collision),
    ``shield/mean_correction_norm`` and the running ``shield/total_interventions``.
    :attr:`totals` keeps the whole run's counts.

    Remember that PPO's buffer holds the **proposed** actions (:mod:`training.rl`).

    :param verbose: SB3 verbosity.
    """

    _KEYS = ("steps", "intervened", "agents", "certified", "collided", "guarded_collisions")

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.totals: dict[str, float] = self._zero()
        self._window: dict[str, float] = self._zero()
        self._n_agents = 1
        self._warned = False

    @staticmethod
    def _zero() -> dict[str, float]:
        out = dict.fromkeys(ShieldStatsCallback._KEYS, 0)
        out.update({f"event_{e}": 0 for e in EVENTS}, correction=0.0)
        return out

    def _on_training_start(self) -> None:
        n = self.training_env.get_attr("n_agents")[0] if self.training_env is not None else 1
        self._n_agents = int(n)

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            s = info.get("shield_env")
            if s is None:
                continue
            for acc in (self._window, self.totals):
                acc["steps"] += 1
                acc["intervened"] += int(s["intervened"])
                acc["agents"] += int(s["agents"])
                acc["certified"] += int(s["certified"])
                acc["collided"] += int(s["collided"])
                acc["correction"] += float(s["correction"])
                if s["event"] is None:
                    acc["guarded_collisions"] += int(s["collided"])
                else:
                    acc[f"event_{s['event']}"] += 1
        return True

    def _on_rollout_end(self) -> None:
        w = self._window
        if w["steps"] == 0:
            if not self._warned:
                warnings.warn(
                    "ShieldStatsCallback: no shield info in the infos; train on a ShieldedVecEnv",
                    stacklevel=2,
                )
                self._warned = True
            return
        steps = w["steps"]
        record = self.logger.record
        record("shield/intervention_rate", w["intervened"] / steps)
        record("shield/agent_intervention_rate", w["agents"] / (steps * self._n_agents))
        record("shield/certified_fraction", w["certified"] / steps)
        record("shield/collision_rate", w["collided"] / steps)
        record("shield/collisions_after_guarded", w["guarded_collisions"])
        for e in EVENTS:
            record(f"shield/event_{e}", w[f"event_{e}"])
        record("shield/mean_correction_norm", w["correction"] / max(1, w["agents"]))
        record("shield/total_interventions", self.totals["intervened"])
        self._window = self._zero()

    def summary(self) -> dict[str, Any]:
        """The whole run's figures (rates over all env-steps, counts)."""
        t = self.totals
        steps = max(1, t["steps"])
        return {
            "env_steps": int(t["steps"]),
            "intervention_rate": t["intervened"] / steps,
            "agent_intervention_rate": t["agents"] / (steps * self._n_agents),
            "certified_fraction": t["certified"] / steps,
            "collision_rate": t["collided"] / steps,
            "collisions_after_guarded": int(t["guarded_collisions"]),
            "events": {e: int(t[f"event_{e}"]) for e in EVENTS},
        }
