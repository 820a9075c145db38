"""``rebar export``: policy files as ONNX graphs (``Gemm`` + ``Relu``, float64), for other tools.

Every network is written to ``--onnx DIR`` under its own name (``agent_0.npz`` ->
``DIR/agent_0.onnx``) with its JSON sidecar, then read back: the weights are the same bits, so
the same ``sha256``, and a certificate of the ``.npz`` files holds for the ``.onnx`` ones
(``rebar verify --policies DIR/agent_*.onnx`` computes the same offsets). Needs the ``onnx``
package (``pip install 'rebar-env[onnx]'``).

Examples::

    rebar export runs/bc-rvo-pair-si --onnx runs/onnx          # a policy directory
    rebar export a.npz b.npz --onnx out/                        # single files
"""

from __future__ import annotations

import argparse

NAME = "export"
HELP = "write policy files (a policy directory or .npz files) as ONNX graphs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rebar export``."""
    parser.add_argument(
        "policies",
        nargs="+",
        help="policy directories (every agent_<i> / avoid_agent_<k> file in them) or files",
    )
    parser.add_argument(
        "--onnx", required=True, metavar="DIR", help="output folder of the .onnx files"
    )


def run(args: argparse.Namespace) -> int:
    """Convert, check each file by loading it back, print one line per file."""
    from training.policies import export_policies

    written = export_policies(args.policies, args.onnx, suffix=".onnx")
    for source, target, digest in written:
        print(f"{source} -> {target}  sha256 {digest[:16]}")
    print(f"{len(written)} policies written to {args.onnx} (each loads back to the same weights)")
    return 0
