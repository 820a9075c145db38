"""The shield's flat infos: the same keys and dtypes on every step, stackable, the nested facts.

The certificate is the session's real, loose single-integrator certificate (tests/conftest.py).
"""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import rebar_env
from shield.runtime.infos import EPISODE_TOTALS, EVENT_CODES, EVENT_NAMES, flat_info_spec
from shield.runtime.wrapper import EVENTS, ShieldWrapper

MODES = ["flag", "shield"]
STACKED_DTYPES = {bool: np.bool_, int: np.int64, float: np.float64}


def _start(rng: np.random.Generator) -> np.ndarray:
    """Starts close together, so uncertified steps and interventions occur."""
    x = np.zeros((2, 4))
    x[0, :2] = rng.uniform(1.0, 9.0, size=2)
    x[1, :2] = np.clip(x[0, :2] + rng.uniform(-3.0, 3.0, size=2), 0.0, 10.0)
    return x


def _episodes(env: ShieldWrapper, n: int, seed: int) -> list[list[dict]]:
    """``n`` episodes of a uniform-random learner: per episode, the infos of every step, reset
    first."""
    rng = np.random.default_rng(seed)
    out = []
    for e in range(n):
        _, infos = env.reset(seed=seed + e, options={"initial_state": _start(rng)})
        steps = [infos]
        while env.agents:
            actions = {a: rng.uniform(-1.2, 1.2, size=2) for a in env.agents}
            steps.append(env.step(actions)[4])
        out.append(steps)
    return out


def test_event_codes_are_a_public_table():
    assert EVENT_NAMES[0] == "no_decision" and EVENT_NAMES[EVENT_CODES["guarded"]] == "guarded"
    assert set(EVENTS) < set(EVENT_CODES)
    assert [EVENT_CODES[name] for name in EVENT_NAMES] == list(range(len(EVENT_NAMES)))


@pytest.mark.parametrize("mode", MODES)
def test_flat_infos_have_the_same_keys_and_dtypes_on_every_step(si_certificate, mode):
    env = ShieldWrapper(
        rebar_env.parallel_env("rvo-pair-si", max_steps=20), si_certificate, mode,
        info_format="flat",
    )  # fmt: skip
    spec = flat_info_spec(2)
    reference = None
    for steps in _episodes(env, 6, seed=10):
        for infos in steps:
            assert set(infos) == set(env.possible_agents)
            for info in infos.values():
                assert "shield" not in info and "shield_episode" not in info
                layout = {k: (type(v), np.shape(v), getattr(v, "dtype", None))
                          for k, v in info.items()}  # fmt: skip
                if reference is None:
                    reference = layout
                assert layout == reference
                for key, (kind, shape) in spec.items():
                    assert isinstance(info[key], kind) and np.shape(info[key]) == shape, key
                assert all(v is not None and not isinstance(v, str) for v in info.values())


@pytest.mark.parametrize("mode", MODES)
def test_a_whole_episode_of_flat_infos_stacks_into_arrays(si_certificate, mode):
    env = ShieldWrapper(
        rebar_env.parallel_env("rvo-pair-si", max_steps=30), si_certificate, mode,
        info_format="flat",
    )  # fmt: skip
    spec = flat_info_spec(2)
    (steps,) = _episodes(env, 1, seed=3)
    for agent in env.possible_agents:
        rows = [infos[agent] for infos in steps]
        stacked = {k: np.stack([row[k] for row in rows]) for k in rows[0]}
        for key, (kind, shape) in spec.items():
            assert stacked[key].shape == (len(rows), *shape), key
            if kind is np.ndarray:
                want = np.bool_ if key == "shield_uncertified_with" else np.float64
            else:
                want = STACKED_DTYPES[kind]
            assert stacked[key].dtype == want, key
        assert stacked["shield_uncertified_with"][:, int(agent[-1])].sum() == 0  # not with itself
        total = stacked["shield_episode_steps"]
        assert np.array_equal(total, np.arange(len(rows)))  # running, zero at reset
        assert np.all(np.diff(stacked["shield_episode_interventions"]) >= 0)
        assert stacked["shield_event"][0] == EVENT_CODES["no_decision"]
        if mode == "flag":
            assert not stacked["shield_intervened"].any()
            assert np.all(stacked["shield_event"] == EVENT_CODES["no_decision"])
        else:
            assert np.all(stacked["shield_event"][1:] != EVENT_CODES["no_decision"])


@pytest.mark.parametrize("mode", MODES)
def test_flat_infos_say_what_the_nested_ones_say(si_certificate, mode):
    def make(fmt: str) -> ShieldWrapper:
        return ShieldWrapper(
            rebar_env.parallel_env("rvo-pair-si", max_steps=25), si_certificate, mode,
            info_format=fmt,
        )  # fmt: skip

    flat_eps, nested_eps = _episodes(make("flat"), 8, seed=20), _episodes(make("nested"), 8, 20)
    seen_events, interventions = set(), 0
    for flat_steps, nested_steps in zip(flat_eps, nested_eps, strict=True):
        assert len(flat_steps) == len(nested_steps)
        for t, (flat, nested) in enumerate(zip(flat_steps, nested_steps, strict=True)):
            for a in flat:
                f, n = flat[a], nested[a]["shield"]
                assert f["cost"] == nested[a]["cost"]
                assert f["shield_certified"] == n["certified"]
                assert f["shield_outside_domain"] == n["outside_domain"]
                assert f["shield_uncertified_pairs"] == len(n["uncertified_pairs"])
                partners = {j for pair in n["uncertified_pairs"] for j in pair} - {int(a[-1])}
                assert set(np.flatnonzero(f["shield_uncertified_with"])) == partners
                if mode == "shield" and t > 0:
                    code = EVENT_CODES["guarded" if n["event"] is None else n["event"]]
                    assert f["shield_event"] == code
                    seen_events.add(EVENT_NAMES[code])
                    assert f["shield_intervened"] == n["shield_intervened"]
                    interventions += f["shield_intervened"]
                    assert f["shield_correction_norm"] == pytest.approx(n["correction_norm"])
                    np.testing.assert_allclose(f["shield_applied_action"], n["applied_action"])
                    np.testing.assert_allclose(f["shield_proposed_action"], n["proposed_action"])
        final_flat, final_nested = flat_steps[-1], nested_steps[-1]
        for a in final_flat:
            totals = final_nested[a]["shield_episode"]
            assert set(totals) == set(EPISODE_TOTALS)
            for name in EPISODE_TOTALS:
                assert final_flat[a][f"shield_episode_{name}"] == totals[name], name
    if mode == "shield":
        assert "guarded" in seen_events and interventions > 0, "the rollouts should intervene"


@pytest.mark.parametrize("mode", MODES)
def test_the_reset_after_an_episode_carries_its_totals(si_certificate, mode):
    env = ShieldWrapper(
        rebar_env.parallel_env("rvo-pair-si", max_steps=15), si_certificate, mode,
        info_format="flat",
    )  # fmt: skip
    episodes = _episodes(env, 4, seed=30)
    for a in env.possible_agents:
        assert all(v == 0 for k, v in episodes[0][0][a].items() if "last_episode" in k)
        for before, after in zip(episodes, episodes[1:], strict=False):
            for name in EPISODE_TOTALS:
                final = before[-1][a][f"shield_episode_{name}"]
                assert all(s[a][f"shield_last_episode_{name}"] == final for s in after), name
            assert after[0][a]["shield_last_episode_steps"] == len(before) - 1 > 0


@pytest.mark.parametrize("mode", MODES)
def test_flat_wrapper_passes_parallel_api_test(si_certificate, mode):
    parallel_api_test(
        ShieldWrapper(
            rebar_env.parallel_env("rvo-pair-si"), si_certificate, mode, info_format="flat"
        ),
        num_cycles=50,
    )


def test_unknown_info_format_is_refused(si_certificate):
    with pytest.raises(ValueError, match="info_format"):
        ShieldWrapper(rebar_env.parallel_env("rvo-pair-si"), si_certificate, info_format="deep")
