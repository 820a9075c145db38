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

__all__ = ["COMPARED", "compare_shielded", "comparison_rows", "plot_comparison"]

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
    :return: ``{"unshielded": metrics, "shielded": metrics, ...}``.
    """
    cert = open_certificate(certificate, scenario.system, f"scenario {scenario.name!r}")
    if kwargs.get("backup") is None:
        kwargs["backup"] = load_policies(cert)
    runs = {
        name: run_episodes(scenario, policy, n_episodes, seed, certificate=cert, mode=mode,
                           **kwargs)  # fmt: skip
        for name, mode in (("unshielded", "flag"), ("shielded", "shield"))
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


def comparison_rows(result: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(label, without shield, with shield)`` rows of a :func:`compare_shielded` result."""
    rows = [(label, result["unshielded"][k], result["shielded"][k]) for k, label in COMPARED]
    rows.append(
        ("success", result["unshielded"]["success_rate"], result["shielded"]["success_rate"])
    )
    for key in ("agent_interventions", "collisions_after_guarded"):
        rows.append((key.replace("_", " "), result["unshielded"][key], result["shielded"][key]))
    for e in EVENTS:
        rows.append(
            (f"event {e}", result["unshielded"]["events"][e], result["shielded"]["events"][e])
        )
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
    w = 0.38
    colors = {"unshielded": "#9aa5b1", "shielded": "#2b7bba"}
    labels = {"unshielded": "without shield", "shielded": "with shield"}
    for off, name in ((-w / 2, "unshielded"), (w / 2, "shielded")):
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
