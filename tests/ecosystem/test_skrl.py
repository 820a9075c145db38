"""skrl drives the plain and the shielded env through its own PettingZoo wrapper.

``skrl.envs.wrappers.torch.wrap_env(env, wrapper="pettingzoo")`` (observations, rewards and
flags as torch tensors), an ``IPPO`` agent (one small Gaussian policy and value model per agent)
and a ``SequentialTrainer`` that trains it for a few rollouts; the agent's recorded transitions
carry the infos. Skipped where ``skrl`` is not installed (``pip install -e .[marl]``).
"""

from __future__ import annotations

import pytest

pytest.importorskip("skrl.envs.wrappers.torch")

from skrl.envs.wrappers.torch import wrap_env  # noqa: E402
from skrl.memories.torch import RandomMemory  # noqa: E402
from skrl.multi_agents.torch.ippo import IPPO  # noqa: E402
from skrl.trainers.torch import SequentialTrainer  # noqa: E402
from skrl.utils.model_instantiators.torch import (  # noqa: E402
    deterministic_model,
    gaussian_model,
)

from tests.ecosystem.helpers import MAX_STEPS, VARIANTS, check_infos, make_env  # noqa: E402

pytestmark = pytest.mark.slow
NET = [{"name": "net", "input": "OBSERVATIONS", "layers": [16], "activations": "tanh"}]
# skrl 2.1 refuses its own defaults of these dict fields in a multi-agent config (an empty dict
# is taken as "some agents missing"): give each agent its own
PER_AGENT = (
    "learning_rate_scheduler_kwargs",
    "observation_preprocessor_kwargs",
    "state_preprocessor_kwargs",
    "value_preprocessor_kwargs",
)


class RecordingIPPO(IPPO):
    """skrl's IPPO, keeping every transition's infos as skrl hands them to the agent."""

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.seen_infos: list[dict] = []

    def record_transition(self, *, infos, **kwargs) -> None:
        self.seen_infos.append(infos)
        super().record_transition(infos=infos, **kwargs)


@pytest.mark.parametrize("variant", VARIANTS)
def test_skrl_wrapper_and_ippo_train_a_few_rollouts(si_certificate, variant):
    env = wrap_env(make_env(variant, si_certificate), wrapper="pettingzoo")
    agents = list(env.possible_agents)
    spaces = {"observation_space": None, "action_space": None, "device": env.device}
    models = {}
    for a in agents:
        spaces["observation_space"] = env.observation_spaces[a]
        spaces["action_space"] = env.action_spaces[a]
        models[a] = {
            "policy": gaussian_model(**spaces, network=NET, output="ACTIONS"),
            "value": deterministic_model(**spaces, network=NET, output="ONE"),
        }
    cfg = {"rollouts": 16, "learning_epochs": 1, "mini_batches": 1}
    cfg.update({key: {a: {} for a in agents} for key in PER_AGENT})
    agent = RecordingIPPO(
        possible_agents=agents,
        models=models,
        memories={a: RandomMemory(memory_size=16, num_envs=env.num_envs) for a in agents},
        observation_spaces=env.observation_spaces,
        state_spaces=env.state_spaces,
        action_spaces=env.action_spaces,
        device=env.device,
        cfg=cfg,
    )
    timesteps = 2 * MAX_STEPS + 5
    trainer = SequentialTrainer(
        env=env,
        agents=agent,
        cfg={"timesteps": timesteps, "headless": True, "disable_progressbar": True,
             "close_environment_at_exit": False},
    )  # fmt: skip
    try:
        trainer.train()
    finally:
        env.close()
    assert len(agent.seen_infos) == timesteps
    for a in agents:
        steps = [infos[a] for infos in agent.seen_infos]
        if variant == "plain":
            check_infos(variant, steps)
            continue
        count = [s["shield_episode_steps"] for s in steps]
        ends = [t + 1 for t in range(len(count) - 1) if count[t + 1] == 1]  # skrl's resets
        assert ends, "the rollout should span an episode end"
        for begin, end in zip([0, *ends], [*ends, len(steps)], strict=True):
            stacked = check_infos(variant, steps[begin:end])
            assert stacked["shield_episode_steps"][0] == 1  # the first step after a reset
