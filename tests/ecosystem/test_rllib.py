"""RLlib drives the plain and the shielded env through its own ``ParallelPettingZooEnv``.

An RLlib ``MultiAgentEnvRunner`` (the new API stack; a PPO module, one shared policy) samples
whole episodes; a callback reads the shield's episode totals from the final infos, where RLlib
callbacks look. Skipped where ``ray[rllib]`` is not installed (``pip install -e .[marl]``).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("ray.rllib.env.wrappers.pettingzoo_env")

from ray.rllib.algorithms.ppo import PPOConfig  # noqa: E402
from ray.rllib.callbacks.callbacks import RLlibCallback  # noqa: E402
from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner  # noqa: E402
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv  # noqa: E402
from ray.tune.registry import register_env  # noqa: E402

from tests.ecosystem.helpers import MAX_STEPS, VARIANTS, check_infos, make_env  # noqa: E402

pytestmark = pytest.mark.slow


class ShieldTotals(RLlibCallback):
    """Logs the shield's interventions per episode, read from the final step's infos."""

    def on_episode_end(self, *, episode, metrics_logger, **kwargs) -> None:
        info = episode.get_infos(-1)["agent_0"]
        if "shield_episode_interventions" in info:
            metrics_logger.log_value("shield_interventions", info["shield_episode_interventions"])


@pytest.mark.parametrize("variant", VARIANTS)
def test_rllib_env_runner_samples_episodes(si_certificate, variant):
    name = f"rebar-{variant}"
    register_env(name, lambda cfg: ParallelPettingZooEnv(make_env(cfg["variant"], cfg["cert"])))
    config = (
        PPOConfig()
        .environment(name, env_config={"variant": variant, "cert": str(si_certificate)})
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda aid, *args, **kw: "shared")
        .env_runners(num_env_runners=0)
        .callbacks(ShieldTotals)
        .debugging(seed=0)
    )
    runner = MultiAgentEnvRunner(config=config)
    try:
        episodes = runner.sample(num_episodes=3, random_actions=False)
        metrics = runner.get_metrics()
    finally:
        runner.stop()
    done = [e for e in episodes if e.is_done]
    assert len(done) >= 3
    interventions = []
    for episode in done:
        assert 0 < episode.env_steps() <= MAX_STEPS
        infos = episode.get_infos()  # per agent, every step's, reset first
        for agent in ("agent_0", "agent_1"):
            stacked = check_infos(variant, list(infos[agent]))
            if variant != "plain":
                assert stacked["shield_episode_steps"][-1] == episode.env_steps()
        if variant != "plain":
            interventions.append(infos["agent_0"][-1]["shield_episode_interventions"])
    if variant == "plain":
        assert "shield_interventions" not in metrics
    else:
        assert "shield_interventions" in metrics
        assert np.all(np.asarray(interventions) >= 0)
        if variant == "shield":
            assert sum(interventions) > 0, "an untrained PPO policy should be overridden"
