"""AgileRL drives the plain and the shielded env through its own PettingZoo vector env.

``agilerl.utils.utils.make_multi_agent_vect_envs`` (an ``AsyncPettingZooVecEnv``: two envs in
worker processes, infos stacked into arrays per key) and an untrained ``IPPO`` choosing the
actions. AgileRL resets a finished env inside its worker and returns the reset's infos in place
of the final ones, so the running totals are seen to fall back to zero there, and the reset's
``shield_last_episode_*`` hold the finished episode's totals. Skipped where
``agilerl`` is not installed (see the README: it pins ``pettingzoo<1.27``).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("agilerl.algorithms")

from agilerl.algorithms import IPPO  # noqa: E402
from agilerl.utils.utils import make_multi_agent_vect_envs  # noqa: E402

from tests.ecosystem.helpers import MAX_STEPS, VARIANTS, check_infos, make_env  # noqa: E402

pytestmark = pytest.mark.slow
N_ENVS = 2


@pytest.mark.parametrize("variant", VARIANTS)
def test_agilerl_vector_env_and_ippo_roll_out(si_certificate, variant):
    def factory():
        return make_env(variant, si_certificate)

    env = make_multi_agent_vect_envs(factory, num_envs=N_ENVS)
    try:
        agents = list(env.agents)
        agent = IPPO(
            [env.single_observation_space(a) for a in agents],
            [env.single_action_space(a) for a in agents],
            agent_ids=agents,
        )
        obs, info = env.reset(seed=0)
        history = [info]
        for _ in range(MAX_STEPS + 5):  # past the end of the first episodes
            action, _, _, _ = agent.get_action(obs, infos=info)
            obs, reward, _, _, info = env.step(action)
            assert all(np.shape(reward[a]) == (N_ENVS,) for a in agents)
            history.append(info)
    finally:
        env.close()
    for a in agents:
        for e in range(N_ENVS):
            steps = [
                {k: v[e] for k, v in step[a].items() if not k.startswith("_")} for step in history
            ]
            assert all(all(step[a][f"_{k}"][e] for k in steps[0]) for step in history)
            if variant == "plain":
                check_infos(variant, steps)
                continue
            count = np.array([s["shield_episode_steps"] for s in steps])
            starts = [0, *np.flatnonzero(count[1:] == 0) + 1]  # AgileRL's resets
            assert len(starts) > 1, "AgileRL returns the reset's infos at an episode end"
            for begin, end in zip(starts, [*starts[1:], len(steps)], strict=True):
                check_infos(variant, steps[begin:end])  # the totals count the episode's steps
                if begin:  # the final infos were replaced: the reset's carry the totals
                    last = steps[begin]["shield_last_episode_steps"]
                    assert last == steps[begin - 1]["shield_episode_steps"] + 1
