"""``rebar plot``: draw a certificate's RBPOAs with the collision set and sampled RBPUAs."""

from __future__ import annotations

import argparse

NAME = "plot"
HELP = "plot a certificate: collision set, RBPOA of every step, sampled RBPUA points"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar plot``."""
    parser.add_argument("certificate", help="certificate JSON written by `rebar verify`")
    parser.add_argument("--out", default=None, help="image path (default: <certificate>.png)")
    parser.add_argument("--samples", type=int, default=200_000,
                        help="sampled states per step for the RBPUA (0: none; needs the policy "
                             "files named in the certificate)")  # fmt: skip
    parser.add_argument("--pairs", type=int, default=6, help="at most this many pairs (default 6)")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed")


def run(args: argparse.Namespace) -> int:
    """Load, sample, draw, save."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from shield.certificate import load_certificate, load_policies
    from shield.plot import plot_pair, save_figure
    from shield.verify.rbpua import area_ratio, rbpua_samples

    cert = load_certificate(args.certificate)
    system = cert.system
    nets = None
    if args.samples > 0:
        try:
            nets = load_policies(cert)
        except (FileNotFoundError, ValueError) as err:
            print(f"plotting without RBPUA samples: {err}")
    entries = cert.entries[: args.pairs]
    if not entries:
        raise ValueError(f"{args.certificate}: the certificate has no pairs to plot")
    cols = min(3, len(entries))
    rows = int(np.ceil(len(entries) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False)
    rng = np.random.default_rng(args.seed)
    nsid = bool(cert.options.get("next_state_in_domain", False))
    for ax, entry in zip(axes.flat, entries, strict=False):
        i, j = entry.agents
        samples = []
        note = ""
        if nets is not None:
            target = system.collision
            for k, poly in enumerate(entry.polygons):
                pts = rbpua_samples(system, nets, i, j, args.samples, rng, target=target,
                                    next_state_in_domain=nsid)  # fmt: skip
                samples.append(pts)
                if k == 0 and poly is not None and len(pts) >= 3:
                    note = f", area ratio {area_ratio(poly, pts):.2f}"
                if poly is None:
                    break
                target = poly
        verdict = "safe" if entry.verified_safe else "not verified"
        plot_pair(ax, system.collision, entry.polygons, samples, empty=entry.empty,
                  title=f"pair ({i}, {j}): {verdict}{note}")  # fmt: skip
    for ax in list(axes.flat)[len(entries):]:
        ax.axis("off")
    out = args.out or str(Path(args.certificate).with_suffix(".png"))
    save_figure(fig, out)
    print(f"wrote {out}")
    return 0
