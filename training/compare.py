"""A policy with and without the runtime shield on the same seeded episodes: the comparison, its
table rows and its bar plot (``rebar evaluate``).

Without the shield means :class:`shield.runtime.wrapper.ShieldWrapper` in ``flag`` mode (the
actions pass through untouched; the certificate only reports which steps were certified); with
the shield means ``shield`` mode. Both runs use the same episode seeds
(:func:`training.episodes.episode_seeds`), so they start from the same states and see the same
noise.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from rebar_env.files import atomic_write
from rebar_env.scenarios import Scenario
from shield.certificate import Certificate, load_policies, open_certificate
from training.datasets import Policy
from training.episodes import EVENTS, run_episodes
from training.policies import PolicySet

__all__ = ["COMPARED", "RUNS", "compare_shielded", "comparison_rows", "plot_comparison"]

COMPARED = (
    ("collision_rate", "collision rate"),
    ("intervention_rate", "intervention rate"),
    ("certified_fraction", "certified steps"),
    ("goal_reach_rate", "goal reach"),
    ("mean_return", "return"),
)
"""The metrics :func:`compare_shielded` puts side by side: ``(key, label)``."""


def compare_shielded(
    scenario: Scenario,
    policy: Policy,
    certificate: Certificate | str | os.PathLike,
    n_episodes: int = 100,
    seed: int = 0,
    **kwargs: Any,
) -> dict[str, Any]:
    """``policy`` without the shield (flag mode) and with it (shield mode), same episodes.

    :param scenario: the scenario.
    :param policy: the joint policy.
    :param certificate: a loaded certificate or its path.
    :param n_episodes: episodes per run.
    :param seed: seeds both runs identically.
    :param kwargs: more :func:`training.episodes.run_episodes` arguments (``backup``,
        ``horizon``, ...).
    :return: ``{"unshielded": metrics, "shielded": metrics, "backup": metrics, ...}``: the
        learner without and with the shield, and the certified backup alone (flag mode) on the
        same episodes, whose own figures say how much the shield can vouch for.
    """
    cert = open_certificate(certificate, scenario.system, f"scenario {scenario.name!r}")
    if kwargs.get("backup") is None:
        kwargs["backup"] = load_policies(cert)
    backup = PolicySet.for_system(kwargs["backup"], scenario.system)
    runs = {
        name: run_episodes(scenario, pol, n_episodes, seed, certificate=cert, mode=mode,
                           **kwargs)  # fmt: skip
        for name, pol, mode in (("unshielded", policy, "flag"), ("shielded", policy, "shield"),
                                ("backup", backup, "flag"))
    }
    cert_path = None if cert.source is None else str(cert.source)
    return {
        "scenario": scenario.name,
        "certificate": cert_path,
        "certificate_verified_safe": cert.verified_safe,
        "episodes": int(n_episodes),
        "seed": int(seed),
        **runs,
    }


RUNS = ("unshielded", "shielded", "backup")
"""The three runs of :func:`compare_shielded`, in the order of :func:`comparison_rows`."""


def comparison_rows(result: dict[str, Any]) -> list[tuple[Any, ...]]:
    """``(label, without shield, with shield, backup alone)`` rows of a :func:`compare_shielded`
    result (a result without the backup's run gets ``None`` there)."""
    runs = [result.get(name) for name in RUNS]

    def row(label: str, get) -> tuple[Any, ...]:
        return (label, *(None if r is None else get(r) for r in runs))

    rows = [row(label, lambda r, k=k: r[k]) for k, label in COMPARED]
    rows.append(row("success", lambda r: r["success_rate"]))
    for key in ("agent_interventions", "collisions_after_guarded",
                "collisions_after_next_step_safe"):  # fmt: skip
        rows.append(row(key.replace("_", " "), lambda r, k=key: r.get(k)))
    for e in EVENTS:
        rows.append(row(f"event {e}", lambda r, e=e: r["events"][e]))
    return rows


def plot_comparison(result: dict[str, Any], path: str | os.PathLike) -> Path:
    """Bar plot of a :func:`compare_shielded` result: rates side by side, and the returns.

    :param result: the comparison.
    :param path: the ``.png`` to write (atomically).
    :return: the path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rates = [(k, label) for k, label in COMPARED if k != "mean_return"]
    fig, (ax, ax_r) = plt.subplots(
        1, 2, figsize=(9, 3.6), gridspec_kw={"width_ratios": [len(rates), 1.2]}
    )
    x = np.arange(len(rates))
    w = 0.27
    colors = {"unshielded": "#9aa5b1", "shielded": "#2b7bba", "backup": "#7fbf7f"}
    labels = {"unshielded": "without shield", "shielded": "with shield", "backup": "backup alone"}
    shown = [name for name in RUNS if name in result]
    for off, name in zip(((np.arange(len(shown)) - (len(shown) - 1) / 2) * w), shown,
                         strict=True):  # fmt: skip
        vals = [result[name][k] for k, _ in rates]
        bars = ax.bar(x + off, vals, w, label=labels[name], color=colors[name])
        ax.bar_label(bars, fmt="%.2f", fontsize=7, padding=1)
        r = result[name]["mean_return"]
        bar = ax_r.bar([off], [r], w, color=colors[name])
        ax_r.bar_label(bar, fmt="%.2f", fontsize=7, padding=1)
    ax.set_xticks(x, [label for _, label in rates])
    ax.set_ylim(0, 1.12)
    ax.set_ylabel("rate")
    ax.legend(loc="upper left", fontsize=8, frameon=False)
    ax_r.set_xticks([0], ["mean return"])
    ax_r.axhline(0, color="black", lw=0.6)
    fig.suptitle(
        f"{result['scenario']}: {result.get('policy', 'policy')}, "
        f"{result['episodes']} episodes (seed {result['seed']})",
        fontsize=10,
    )
    fig.tight_layout()
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120), suffix=".png")
    finally:
        plt.close(fig)
