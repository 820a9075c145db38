"""``rebar demo``: train, verify, shield and film a ReLU pair, end to end, in a few minutes.

Everything is made inside the run from the package alone (no download, no file from outside):

1. **data** -- RVO expert labels for ``rvo-pair-di``: states uniform in the domain X plus the
   states visited by expert rollouts (:mod:`training.datasets`).
2. **train** -- behavior cloning of one small ReLU network per agent (:func:`training.bc.train_bc`),
   then a batched evaluation of the clone beside the expert (collisions, goals, imitation error).
3. **verify** -- ReBAR: one-step and multi-step RBPOAs of the pair by MILP
   (:func:`shield.rebar.verify_pair`) with a per-MILP time limit (a stopped MILP keeps a sound,
   looser offset; the count is reported), written as ``certificate.json``.
4. **rbpua** -- sampled under-approximations (:mod:`shield.rbpua`): ``area(RBPOA) / area(hull)``
   per step, the count of sampled true members outside the RBPOA (must be 0), and ``rbpoa.png``.
5. **rollouts** -- seeded episodes of the verified pair through
   ``ShieldWrapper(mode="flag")`` (certified steps, collisions, collisions right after a certified
   step: must be 0), and of an unsafe learner (uniform random actions) without and with
   ``ShieldWrapper(mode="shield")`` (collisions, interventions, events; collisions right after a
   step the shield accepted: must be 0).
6. **gif** -- ``episode.gif`` (the verified pair, RBPOA overlay drawn by the wrapper) and
   ``episode-shield.gif`` (the random learner under the shield).

``summary.json`` is rewritten after every stage (``completed_stages``, ``complete``), every
artefact is written atomically as it is produced, so an interrupted run leaves the finished
stages readable. A failing stage raises :class:`DemoStageError` naming it.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from training.io import write_json

__all__ = ["DemoConfig", "DemoStageError", "FULL", "QUICK", "run_demo", "with_overrides"]


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of one demo run (:data:`FULL` and :data:`QUICK` are the two presets)."""

    scenario: str = "rvo-pair-di"
    """The two-agent scenario to train and verify."""
    samples: int = 500_000
    """Uniform-in-X expert samples for behavior cloning."""
    rollout_episodes: int = 2000
    """Expert episodes whose visited states are added to the data."""
    hidden: tuple[int, ...] = (8, 8)
    """Hidden ReLU layer widths of each agent's policy ([8, 8] imitates RVO collision-free here
    and its MILPs finish within the time limit; [10, 10] roughly doubles the verification)."""
    epochs: int = 40
    """Maximum behavior-cloning epochs (early stopping may end sooner)."""
    batch_size: int = 2048
    """Behavior-cloning minibatch size."""
    eval_episodes: int = 500
    """Batched evaluation episodes of the expert and of the clone."""
    directions: int = 20
    """RBPOA facet directions, evenly spaced from (1, 0)."""
    steps: int = 3
    """Backward steps of the multi-step RBPOA (step 1 is the one-step RBPOA)."""
    time_limit: float = 2.5
    """Seconds per MILP (a stopped MILP keeps a sound, looser offset)."""
    rbpua_samples: int = 400_000
    """Sampled joint states per step for the RBPUA."""
    episodes: int = 50
    """Seeded episodes of each rollout (verified pair, random learner, shielded learner)."""
    gif_size: int = 384
    """Frame size of the GIFs in pixels."""


FULL = DemoConfig()
"""The sizes of ``rebar demo`` (about 2-3 minutes on a shared 2-core machine)."""

QUICK = DemoConfig(
    samples=30_000,
    rollout_episodes=50,
    epochs=10,
    batch_size=512,
    eval_episodes=50,
    directions=8,
    steps=3,
    time_limit=0.5,
    rbpua_samples=20_000,
    episodes=3,
    gif_size=256,
)
"""The sizes of ``rebar demo --quick`` (well under a minute): every stage, smallest figures."""


class DemoStageError(RuntimeError):
    """A demo stage failed; the message names the stage and the cause.

    :param stage: the stage name.
    :param cause: the original exception.
    """

    def __init__(self, stage: str, cause: BaseException) -> None:
        super().__init__(f"demo stage {stage!r} failed: {type(cause).__name__}: {cause}")
        self.stage = stage
        self.cause = cause


@dataclass
class _Run:
    out: Path
    config: DemoConfig
    seed: int
    progress: bool
    summary: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    start: float = field(default_factory=time.perf_counter)

    def write(self, complete: bool = False, **extra: Any) -> None:
        self.summary["timings_s"] = dict(self.timings)
        self.summary["completed_stages"] = list(self.timings)
        self.summary["complete"] = complete
        self.summary.update(extra)
        write_json(self.out / "summary.json", self.summary)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        except KeyboardInterrupt:
            self.write(interrupted_in=name)
            raise
        except DemoStageError:
            raise
        except Exception as err:  # re-raised with the stage's name
            self.write(failed_stage=name, error=f"{type(err).__name__}: {err}")
            raise DemoStageError(name, err) from err
        self.timings[name] = time.perf_counter() - t0
        self.write()


def _bar(progress: bool, **kw: Any):
    from tqdm.auto import tqdm

    return tqdm(disable=not progress, file=sys.stderr, **kw)


# -- stages -------------------------------------------------------------------------------------
def _stage_data(run: _Run, scenario) -> Any:
    from training.datasets import collect_rollouts, collect_uniform, get_expert

    cfg = run.config
    expert = get_expert("default", scenario)
    ds = collect_uniform(scenario, expert, cfg.samples, run.seed, progress=run.progress)
    roll = collect_rollouts(
        scenario, expert, cfg.rollout_episodes, run.seed + 1, progress=run.progress
    )
    ds = ds.concat(roll)
    ds.meta["expert"] = scenario.expert
    run.summary["data"] = {
        "expert": scenario.expert,
        "uniform_samples": cfg.samples,
        "rollout_episodes": cfg.rollout_episodes,
        "rollout_samples": len(roll),
        "total_samples": len(ds),
    }
    return ds, expert


def _stage_train(run: _Run, scenario, ds, expert) -> tuple[Any, list[Path]]:
    from training.bc import BCConfig, train_bc
    from training.episodes import run_episodes

    cfg = run.config
    pol_dir = run.out / "policies"
    bc = BCConfig(
        hidden_sizes=list(cfg.hidden),
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        patience=max(3, cfg.epochs // 4),
        seed=run.seed,
        progress=run.progress,
    )
    result = train_bc(scenario, ds, bc, pol_dir)
    paths = [pol_dir / f"agent_{i}.npz" for i in range(scenario.n_agents)]
    s = result.summary
    kw = dict(n_episodes=cfg.eval_episodes, seed=run.seed + 2, progress=run.progress)
    ev_expert = run_episodes(scenario, expert, desc="expert", **kw)
    ev_bc = run_episodes(scenario, result.policies, expert=expert, desc="clone", **kw)
    keys = ("collision_rate", "goal_reach_rate", "success_rate", "out_of_domain_rate",
            "mean_episode_length")  # fmt: skip
    run.summary["train"] = {
        "policies": [str(p) for p in paths],
        "sha256": result.policies.sha256(),
        "hidden_sizes": s["hidden_sizes"],
        "val_loss": s["val_loss"],
        "baseline_val_loss": s["baseline_val_loss"],
        "epochs": [a["epochs"] for a in s["agents"]],
        "eval_episodes": cfg.eval_episodes,
        "expert": {k: ev_expert[k] for k in keys},
        "bc": {**{k: ev_bc[k] for k in keys}, "imitation_mse": ev_bc["imitation_mse"]},
    }
    return result.policies, paths


def _stage_verify(run: _Run, scenario, policies, paths: list[Path]):
    from rebar_env.geometry import unit_directions
    from shield.certificate import build_certificate, load_certificate, write_certificate
    from shield.verify.rebar import verify_pair

    cfg = run.config
    system = scenario.system
    nets = list(policies.networks)
    D = unit_directions(cfg.directions)
    pairs = list(system.pairs)
    results = []
    with _bar(run.progress, total=len(pairs) * cfg.steps * len(D), unit="MILP",
              desc="verify") as bar:  # fmt: skip
        for i, j in pairs:
            bar.set_description(f"verify pair ({i}, {j})")
            results.append(
                verify_pair(
                    system,
                    nets,
                    i,
                    j,
                    D,
                    steps=cfg.steps,
                    time_limit=cfg.time_limit,
                    progress=bar.update,
                )  # fmt: skip
            )
    cert_path = run.out / "certificate.json"
    data = build_certificate(system, nets, [str(p.resolve()) for p in paths], D, results,
                             steps=cfg.steps, time_limit=cfg.time_limit)  # fmt: skip
    write_certificate(cert_path, data)
    cert = load_certificate(cert_path)
    steps_out = []
    for k in range(cfg.steps):
        st = [r.steps[k] for r in results]
        polys = [s.polygon for s in st]
        steps_out.append({
            "step": k + 1,
            "area": [None if p is None else p.area for p in polys],
            "empty": [s.empty for s in st],
            "verified_inside_collision_set": [s.verified_safe for s in st],
            "directions_time_limited": int(sum(s.status.count("time_limit") for s in st)),
            "directions_unbounded": int(sum(o is None for s in st if not s.empty
                                            for o in s.offsets)),
            "milp_seconds": float(sum(sum(s.profile.seconds_milp) for s in st)),
            "binaries": [s.profile.binaries for s in st],
        })  # fmt: skip
    run.summary["verify"] = {
        "certificate": str(cert_path),
        "directions": cfg.directions,
        "steps": cfg.steps,
        "time_limit_s": cfg.time_limit,
        "milps": len(pairs) * cfg.steps * cfg.directions,
        "directions_time_limited": int(sum(s["directions_time_limited"] for s in steps_out)),
        "verified_safe": bool(cert.verified_safe),
        "collision_area": system.collision.area,
        "per_step": steps_out,
        "pair_seconds": [r.seconds for r in results],
    }
    return cert


def _stage_rbpua(run: _Run, scenario, policies, cert) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shield.plot import plot_pair, save_figure
    from shield.verify.rbpua import area_ratio, rbpua_samples

    cfg = run.config
    system = scenario.system
    nets = list(policies.networks)
    rng = np.random.default_rng(run.seed + 3)
    entries = list(cert.entries)
    fig, axes = plt.subplots(len(entries), 2, figsize=(11, 5.5 * len(entries)), squeeze=False)
    per_pair = []
    with _bar(run.progress, total=len(entries) * cfg.steps, unit="step", desc="rbpua") as bar:
        for (ax1, ax2), entry in zip(axes, entries, strict=True):
            i, j = entry.agents
            target = system.collision
            samples, ratios, outside, kept = [], [], [], []
            for k, poly in enumerate(entry.polygons):
                if target is None:  # the previous step is empty or unbounded: nothing to aim at
                    bar.update(1)
                    continue
                pts = rbpua_samples(system, nets, i, j, cfg.rbpua_samples, rng, target=target)
                samples.append(pts)
                kept.append(len(pts))
                if entry.empty[k]:
                    ratios.append(None)
                    outside.append(len(pts))  # an empty RBPOA admits no member
                elif poly is None:
                    ratios.append(None)
                    outside.append(0)
                else:
                    r = area_ratio(poly, pts) if len(pts) >= 3 else float("inf")
                    ratios.append(r if np.isfinite(r) else None)
                    outside.append(int((~poly.contains(pts)).sum()) if len(pts) else 0)
                target = poly
                bar.update(1)
            r1 = ratios[0] if ratios else None
            note = f", area ratio {r1:.2f}" if r1 is not None else ""
            verdict = "verified safe" if entry.verified_safe else "not verified safe"
            plot_pair(ax1, system.collision, entry.polygons[:1], samples[:1], empty=entry.empty,
                      title=f"pair ({i}, {j}), one step: {verdict}{note}")  # fmt: skip
            plot_pair(ax2, system.collision, entry.polygons, (), empty=entry.empty,
                      title=f"pair ({i}, {j}), {len(entry.polygons)} steps: RBPOA (solid) and "
                            "hull of the sampled RBPUA (dashed)")  # fmt: skip
            _draw_hulls(ax2, samples)
            per_pair.append({
                "agents": [i, j],
                "samples_per_step": cfg.rbpua_samples,
                "members_found": kept,
                "area_ratio": ratios,
                "members_outside_rbpoa": outside,
            })  # fmt: skip
    fig.suptitle(f"{scenario.name}: collision set (red), RBPOAs (blue), RBPUA samples (grey)",
                 fontsize=11)  # fmt: skip
    png = run.out / "rbpoa.png"
    save_figure(fig, png)
    plt.close(fig)
    run.summary["rbpua"] = {
        "figure": str(png),
        "pairs": per_pair,
        "area_ratio_step1": per_pair[0]["area_ratio"][0] if per_pair else None,
        "members_outside_rbpoa": int(sum(sum(p["members_outside_rbpoa"]) for p in per_pair)),
    }


def _draw_hulls(ax, samples: list[np.ndarray]) -> None:
    """Dashed convex hulls of each step's RBPUA samples, coloured like the step's RBPOA."""
    import matplotlib.pyplot as plt

    from rebar_env.geometry import Polygon

    colors = plt.cm.Blues(np.linspace(0.45, 0.9, max(1, len(samples))))
    for k, pts in enumerate(samples):
        if len(pts) < 3:
            continue
        try:
            v = Polygon.from_vertices(pts).vertices
        except ValueError:
            continue
        v = np.vstack([v, v[:1]])
        ax.plot(v[:, 0], v[:, 1], "--", color=colors[k], lw=1.2,
                label=f"RBPUA hull step {k + 1}")  # fmt: skip
    ax.legend(loc="upper right", fontsize=7)


def _rollout(scenario, cert, policies, *, learner: str, mode: str, episodes: int, seed: int,
             progress: bool, desc: str, gif: Path | None = None, gif_size: int = 384) -> dict:
    """Seeded episodes through a :class:`~shield.runtime.wrapper.ShieldWrapper` (one step of
    certification ahead; the multi-step figures are counted beside it), as the episode runner
    counts them. ``learner``: ``"verified"`` (the certified policies), ``"random"`` (uniform in U)
    or ``"greedy"`` (straight to the goal, blind to the others). ``mode``: ``"flag"`` (actions
    pass through: the unshielded runs) or ``"shield"``."""
    from training.episodes import run_episodes
    from training.learners import resolve_policy

    policy = policies if learner == "verified" else resolve_policy(learner, scenario)[0]
    out = run_episodes(scenario, policy, episodes, seed, certificate=cert, mode=mode,
                       backup=list(policies.networks), horizon=1, progress=progress, desc=desc,
                       gif=gif, gif_size=gif_size)  # fmt: skip
    return {"learner": learner, "shield_mode": mode, **out}


# -- the pipeline -------------------------------------------------------------------------------
ARTEFACTS = ("summary.json", "certificate.json", "rbpoa.png", "episode.gif", "episode-shield.gif",
             "policies/agent_*.npz", "policies/agent_*.json", "policies/summary.json")  # fmt: skip
"""What a demo run writes inside its folder (a new run first removes these, and only these, so a
failed rerun never leaves a certificate of other policies beside the new ones)."""


def _remove_previous(out: Path) -> None:
    for pattern in ARTEFACTS:
        for path in out.glob(pattern):
            if path.is_file():
                path.unlink()


def run_demo(
    out_dir: str | os.PathLike = "rebar-demo",
    quick: bool = False,
    seed: int = 0,
    progress: bool = True,
    config: DemoConfig | None = None,
) -> dict[str, Any]:
    """Train, verify, shield and film a ReLU pair; write the report folder; return the summary.

    :param out_dir: the report folder (created; files in it are overwritten).
    :param quick: use the :data:`QUICK` sizes (every stage, smallest figures).
    :param seed: seeds the data, training, sampling and episodes.
    :param progress: show tqdm progress bars (on stderr).
    :param config: explicit sizes (overrides ``quick``).
    :return: the summary (also written to ``out_dir/summary.json``).
    :raises DemoStageError: a stage failed (the message names it; finished stages stay on disk).
    """
    from rebar_env.scenarios import make_scenario
    from training.seeding import seed_everything

    cfg = config or (QUICK if quick else FULL)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _remove_previous(out)
    run = _Run(out=out, config=cfg, seed=int(seed), progress=progress)
    run.summary = {
        "demo": "quick" if cfg == QUICK else ("full" if cfg == FULL else "custom"),
        "seed": int(seed),
        "config": asdict(cfg),
        "out_dir": str(out),
    }
    with run.stage("setup"):
        seed_everything(seed)
        scenario = make_scenario(cfg.scenario)
        if scenario.n_agents < 2:
            raise ValueError(f"scenario: {cfg.scenario!r} needs at least two agents")
        run.summary["scenario"] = scenario.name
        run.summary["system_hash"] = scenario.system.content_hash()
    with run.stage("data"):
        ds, expert = _stage_data(run, scenario)
    with run.stage("train"):
        policies, paths = _stage_train(run, scenario, ds, expert)
    del ds
    with run.stage("verify"):
        cert = _stage_verify(run, scenario, policies, paths)
    with run.stage("rbpua"):
        _stage_rbpua(run, scenario, policies, cert)
    common = dict(episodes=cfg.episodes, progress=progress, gif_size=cfg.gif_size)
    with run.stage("rollout_verified"):
        run.summary["rollout_verified"] = _rollout(
            scenario, cert, policies, learner="verified", mode="flag", seed=seed + 10_000,
            desc="verified pair (flag)", gif=out / "episode.gif", **common,
        )  # fmt: skip
    for learner in ("random", "greedy"):
        for mode in ("flag", "shield"):
            key = f"rollout_{learner}" + ("_shield" if mode == "shield" else "")
            gif = out / "episode-shield.gif" if (learner, mode) == ("greedy", "shield") else None
            with run.stage(key):
                run.summary[key] = _rollout(
                    scenario, cert, policies, learner=learner, mode=mode, seed=seed + 20_000,
                    desc=f"{learner} learner" + (" + shield" if mode == "shield" else ""),
                    gif=gif, **common,
                )  # fmt: skip
    run.timings["total"] = time.perf_counter() - run.start
    run.write(complete=True)
    return run.summary


def with_overrides(config: DemoConfig, **overrides: Any) -> DemoConfig:
    """``config`` with some sizes replaced (``None`` values are ignored).

    :param config: the base sizes.
    :param overrides: :class:`DemoConfig` fields.
    :raises ValueError: unknown field or a size below its minimum.
    """
    given = {k: v for k, v in overrides.items() if v is not None}
    unknown = set(given) - set(DemoConfig.__dataclass_fields__)
    if unknown:
        raise ValueError(f"demo config: unknown field(s) {sorted(unknown)}")
    if "hidden" in given:
        given["hidden"] = tuple(given["hidden"])
    cfg = replace(config, **given)
    mins = dict(samples=100, rollout_episodes=1, epochs=1, eval_episodes=1, directions=3, steps=1,
                rbpua_samples=1, episodes=1, gif_size=64)  # fmt: skip
    for name, low in mins.items():
        if getattr(cfg, name) < low:
            raise ValueError(f"{name}: must be >= {low}, got {getattr(cfg, name)!r}")
    if not cfg.time_limit > 0:
        raise ValueError(f"time_limit: must be positive seconds, got {cfg.time_limit!r}")
    return cfg
