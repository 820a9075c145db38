"""``rebar demo``: the quick run end to end, its report folder, and stage failures."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from rebar_env.scenarios import make_scenario
from shield import load_certificate, load_network
from shield.certificate import check_policies
from training.cli import main
from training.commands.demo import format_table
from training.demo import QUICK, DemoStageError, run_demo, with_overrides

ROLLOUTS = ("rollout_verified", "rollout_random", "rollout_random_shield", "rollout_greedy",
            "rollout_greedy_shield")  # fmt: skip
STAGES = ("setup", "data", "train", "verify", "rbpua") + ROLLOUTS


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["demo", "--quick", "--out", str(out)])
    return out, rc, buf.getvalue()


@pytest.mark.slow
def test_quick_demo_writes_every_artefact(quick_run):
    out, rc, printed = quick_run
    assert rc == 0
    system = make_scenario(QUICK.scenario).system
    nets = [load_network(out / "policies" / f"agent_{i}.npz") for i in range(system.n_agents)]
    cert = load_certificate(out / "certificate.json")
    check_policies(cert, nets)  # raises on a hash mismatch
    assert cert.policy_hashes == [n.sha256() for n in nets]
    assert cert.system == system and cert.complete
    for name in ("rbpoa.png", "episode.gif", "episode-shield.gif"):
        path = out / name
        assert path.stat().st_size > 0
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            assert im.size[0] > 0 and im.size[1] > 0
            if name.endswith(".gif"):
                assert im.n_frames > 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["demo"] == "quick"
    assert "verified pair (flag)" in printed and "random + shield" in printed
    assert printed.strip() == format_table(summary).strip()


@pytest.mark.slow
def test_quick_demo_summary_figures(quick_run):
    out, _, _ = quick_run
    s = json.loads((out / "summary.json").read_text())
    cert = load_certificate(out / "certificate.json")
    cfg = s["config"]
    # timings: every stage, positive, total covers them
    t = s["timings_s"]
    assert set(STAGES) <= set(t) and "total" in t
    assert all(t[k] > 0 for k in STAGES)
    assert t["total"] >= max(t[k] for k in STAGES)
    # data and training
    assert s["data"]["total_samples"] == cfg["samples"] + s["data"]["rollout_samples"]
    assert s["train"]["sha256"] == cert.policy_hashes
    assert 0 <= s["train"]["val_loss"]
    # verification: the summary agrees with the certificate
    v = s["verify"]
    assert v["verified_safe"] == cert.verified_safe
    assert v["milps"] == len(cert.pairs) * cfg["steps"] * cfg["directions"]
    assert 0 <= v["directions_time_limited"] <= v["milps"]
    entry = cert.entries[0]
    for k, st in enumerate(v["per_step"]):
        poly = entry.polygons[k]
        assert st["area"][0] == (None if poly is None else pytest.approx(poly.area))
        raw = list(entry.steps[k].status)
        assert st["directions_time_limited"] == raw.count("time_limit")
    # RBPUA: sampled true members never leave the RBPOA; the hull is inside it
    r = s["rbpua"]
    assert r["members_outside_rbpoa"] == 0
    for ratio in r["pairs"][0]["area_ratio"]:
        assert ratio is None or ratio >= 1.0 - 1e-6
    assert r["area_ratio_step1"] is not None and r["pairs"][0]["members_found"][0] >= 3
    # rollouts: counts consistent with the episodes
    max_steps = make_scenario(s["scenario"]).max_steps
    for key in ROLLOUTS:
        ro = s[key]
        assert ro["episodes"] == cfg["episodes"]
        assert ro["episodes"] <= ro["steps"] <= ro["episodes"] * max_steps
        assert 0.0 <= ro["certified_fraction"] <= 1.0
        assert 0.0 <= ro["certified_fraction_multi"] <= ro["certified_fraction"] + 1e-12
        assert ro["collision_episodes"] <= ro["episodes"]
        assert ro["collision_episodes"] <= ro["collision_steps"] <= ro["steps"]
        assert 0 <= ro["intervention_rate"] <= 1
        if ro["shield_mode"] == "flag":
            assert ro["intervention_rate"] == 0 and ro["agent_interventions"] == 0
        else:
            assert ro["collisions_after_guarded"] == 0
            assert (
                ro["guarded_steps"] + sum(ro["events"].values())
                == (ro["steps"])
            )
    # the certified policies never collide right after a certified step
    assert s["rollout_verified"]["collisions_after_certified"] == 0
    assert s["rollout_verified"]["learner"] == "verified"


def test_failed_stage_is_named_and_finished_stages_stay(tmp_path):
    cfg = with_overrides(QUICK, samples=2000, rollout_episodes=2, epochs=1)
    bad = type(cfg)(**{**cfg.__dict__, "time_limit": -1.0})  # only the verifier refuses it
    (tmp_path / "certificate.json").write_text("{}")  # a previous run's, for other policies
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(DemoStageError, match="'verify'") as info:
        run_demo(tmp_path, config=bad, progress=False)
    assert info.value.stage == "verify"
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["failed_stage"] == "verify" and s["complete"] is False
    assert s["completed_stages"] == ["setup", "data", "train"]
    assert (tmp_path / "policies" / "agent_0.npz").is_file()
    assert not (tmp_path / "certificate.json").exists()
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_cli_rejects_bad_sizes(tmp_path, capsys):
    assert main(["demo", "--quick", "--directions", "2", "--out", str(tmp_path)]) == 2
    assert "directions" in capsys.readouterr().err
    assert not (tmp_path / "summary.json").exists()


def test_overrides_validate_names_and_keep_preset():
    assert with_overrides(QUICK) == QUICK
    assert with_overrides(QUICK, hidden=[4]).hidden == (4,)
    with pytest.raises(ValueError, match="unknown"):
        with_overrides(QUICK, colour=1)
    with pytest.raises(ValueError, match="time_limit"):
        with_overrides(QUICK, time_limit=0.0)
    assert np.isfinite(QUICK.time_limit)
