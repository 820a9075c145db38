"""Run a benchmark of this tree and of another git revision side by side, and print the ratios.

These machines are noisy (their speed drifts by 1.5x within hours), so two figures taken at
different times say little. This script extracts the other revision into a temporary folder
(``git archive``, nothing in the checkout changes), then runs the same benchmark script in both
trees alternately (this tree, the baseline, this tree, ...), each as its own process with the
tree on ``PYTHONPATH``, reads the JSON each run writes (``--json``), and prints, for every
number in it, the median of each tree and the median of the per-pair ratios this/baseline.

    python benchmarks/bench_vs.py --baseline e4bb68b --rounds 3 -- bench_env.py --repeats 3
    python benchmarks/bench_vs.py --baseline HEAD~1 --keys steps_per_s -- bench_online.py

The benchmark script must exist in both trees and accept ``--json PATH`` (with ``--this-script``,
this tree's script runs in both, in each tree's folder: for scripts that time a command of the
tree they run in, such as ``bench_verify_cli.py``); ``../shared`` (the
reference material beside the checkout) is linked beside the extracted tree too. ``--keys`` keeps
only the figures whose path contains one of the given words. Timings of the verifier mean seconds
(lower is better); rates mean per second (higher is better): the ratio is always this/baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def extract(revision: str, dest: Path) -> Path:
    """The tree of ``revision`` (a git revision of this checkout) extracted into ``dest``."""
    archive = dest / "tree.tar"
    with archive.open("wb") as fh:
        subprocess.run(["git", "archive", revision], cwd=ROOT, stdout=fh, check=True)
    tree = dest / "tree"
    tree.mkdir()
    with tarfile.open(archive) as tar:
        tar.extractall(tree, filter="data")
    shared = ROOT.parent / "shared"  # the reference material lives beside the checkout
    if shared.is_dir():
        (dest / "shared").symlink_to(shared)
    return tree


def numbers(data: Any, prefix: str = "") -> dict[str, float]:
    """Every number in a JSON document, by its path (``a.b[2].c``); bools are left out."""
    out: dict[str, float] = {}
    if isinstance(data, dict):
        for k, v in data.items():
            out.update(numbers(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(data, list):
        for k, v in enumerate(data):
            out.update(numbers(v, f"{prefix}[{k}]"))
    elif isinstance(data, (int, float)) and not isinstance(data, bool):
        out[prefix] = float(data)
    return out


def run_once(
    tree: Path, script: str, args: list[str], out: Path, script_tree: Path | None = None
) -> dict[str, float]:
    """One run of ``script`` (of ``script_tree``, default ``tree``) in ``tree``; its figures."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    src = (script_tree or tree) / "benchmarks" / script
    cmd = [sys.executable, str(src), *args, "--json", str(out)]
    subprocess.run(cmd, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
    return numbers(json.loads(out.read_text()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", required=True, help="the git revision to compare with")
    p.add_argument("--rounds", type=int, default=3, help="runs of each tree, alternating")
    p.add_argument("--keys", default=None, help="comma list: keep figures whose path has one")
    p.add_argument("--json", default=None, help="write the medians and ratios here")
    p.add_argument("--this-script", action="store_true",
                   help="run this tree's script in both trees (each in its own folder)")
    p.add_argument("script", help="the benchmark script in benchmarks/, e.g. bench_env.py")
    p.add_argument("args", nargs=argparse.REMAINDER, help="its arguments (after --)")
    a = p.parse_args(argv)
    args = [x for x in a.args if x != "--"]
    keys = None if a.keys is None else [k.strip() for k in a.keys.split(",") if k.strip()]
    runs: dict[str, list[dict[str, float]]] = {"this": [], "baseline": []}
    with tempfile.TemporaryDirectory(prefix="bench-vs-") as tmp:
        trees = {"this": ROOT, "baseline": extract(a.baseline, Path(tmp))}
        for r in range(a.rounds):
            for name in ("this", "baseline"):
                out = Path(tmp) / f"{name}-{r}.json"
                src = ROOT if a.this_script else None
                runs[name].append(run_once(trees[name], a.script, args, out, src))
                print(f"round {r + 1}/{a.rounds}: {name} done", file=sys.stderr)
    common = sorted(set.intersection(*(set(d) for d in runs["this"] + runs["baseline"])))
    if keys is not None:
        common = [k for k in common if any(w in k for w in keys)]
    rows = []
    for k in common:
        this = [d[k] for d in runs["this"]]
        base = [d[k] for d in runs["baseline"]]
        ratios = [t / b for t, b in zip(this, base, strict=True) if b != 0]
        rows.append({"figure": k, "this": statistics.median(this),
                     "baseline": statistics.median(base),
                     "ratio": statistics.median(ratios) if ratios else None,
                     "ratio_min": min(ratios) if ratios else None,
                     "ratio_max": max(ratios) if ratios else None})  # fmt: skip
    width = max((len(r["figure"]) for r in rows), default=10)
    print(f"{a.script} {' '.join(args)}: this tree vs {a.baseline}, {a.rounds} alternating "
          "rounds, medians; ratio = this / baseline (median of the per-round ratios, range)")
    print(f"{'figure':<{width}}  {'this':>12}  {'baseline':>12}  {'ratio':>7}  range")
    for r in rows:
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.3f}"
        span = "" if r["ratio"] is None else f"{r['ratio_min']:.3f}-{r['ratio_max']:.3f}"
        print(f"{r['figure']:<{width}}  {r['this']:>12.6g}  {r['baseline']:>12.6g}  {ratio:>7}  "
              f"{span}")  # fmt: skip
    if a.json:
        Path(a.json).write_text(json.dumps({"baseline": a.baseline, "script": a.script,
                                            "args": args, "rounds": a.rounds, "rows": rows},
                                           indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
