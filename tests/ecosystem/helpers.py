"""What the ecosystem tests share: the three envs a library drives, and the check of the infos
it hands back (the flat shield infos, the same keys and dtypes on every step, stackable)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

import rebar_env
from shield.runtime.infos import EVENT_CODES, flat_info_spec
from shield.runtime.wrapper import ShieldWrapper

SCENARIO = "rvo-pair-si"
MAX_STEPS = 20
VARIANTS = ("plain", "flag", "shield")
"""The plain env, and the shielded env in flag and in shield mode (flat infos)."""


def make_env(variant: str, certificate: str | Path | None, max_steps: int = MAX_STEPS) -> Any:
    """The parallel env of ``variant``: ``"plain"``, or wrapped by the shield in that mode.

    :param certificate: the certificate's path (unused for ``"plain"``).
    """
    env = rebar_env.parallel_env(SCENARIO, max_steps=max_steps)
    if variant == "plain":
        return env
    return ShieldWrapper(env, str(certificate), mode=variant, info_format="flat")


def check_infos(variant: str, steps: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Check one agent's infos of one episode, in order, as the library returned them, and stack
    them: every step has the same keys, each stacks into one array of a fixed dtype, and for a
    shielded env the flat keys are there and the running totals count the steps.

    :param steps: one agent's info per step (reset first where the library keeps it).
    :return: the stacked arrays by key.
    """
    assert steps, "the library returned no infos"
    keys = set(steps[0])
    assert all(set(info) == keys for info in steps), "the keys changed during the episode"
    stacked = {k: np.stack([np.asarray(info[k]) for info in steps]) for k in keys}
    assert {"cost", "collided"} <= keys
    if variant == "plain":
        assert not any(k.startswith("shield") for k in keys)
        return stacked
    assert set(flat_info_spec(2)) <= keys
    for key, (_, shape) in flat_info_spec(2).items():
        assert stacked[key].shape == (len(steps), *shape), key
        assert stacked[key].dtype.kind in "bif", key
    count = stacked["shield_episode_steps"]
    assert np.all(np.diff(count) == 1), "one step of the totals per step"
    if variant == "flag":
        assert np.all(stacked["shield_event"] == EVENT_CODES["no_decision"])
        assert not stacked["shield_intervened"].any()
    return stacked
