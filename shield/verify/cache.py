"""The on-disk cache of finished pairs, keyed by everything a pair's result depends on.

:class:`PairCache` stores each finished pair under a key that fixes its computation completely
(:func:`pair_cache_key`): the system hash, the number of agents and the joint-state layout,
*which* agents ``i`` and ``j`` are, the sha256 of their two policies, the directions, the options
and :func:`verifier_source_hash`, the hash of every source file the verifier imports. The pair
model uses the policies of ``i`` and ``j`` only (every policy reads the whole joint state in agent
order, so the indices are part of the key), hence changing one agent's policy is a cache miss for
exactly the pairs involving that agent and a hit for every other.

The source files are not listed by hand: :func:`verifier_sources` reads the import statements of
the verifier (those inside functions too) and follows them through the ``shield`` and
``rebar_env`` packages, package ``__init__`` files included, so a module added to the verifier
joins the key by being imported.

Entries are authenticated: each file carries an HMAC-SHA256 of its key fields and its pair
entry under a random per-user key kept beside them (``<root>/key``, created ``0600``). The key
hash alone is public (anyone can recompute it), so without the MAC an edited offset would be
read back as a result; with it, an edited entry, or one copied from another cache, is a miss
and is recomputed.
"""

from __future__ import annotations

import ast
import hashlib
import hmac
import json
import os
import secrets
import stat
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from rebar_env.files import atomic_write
from rebar_env.system import MultiAgentSystem
from shield.certificate import PairEntry
from shield.network import ReLUNetwork
from shield.verify.inputs import check_directions
from shield.verify.options import VerifyOptions

__all__ = [
    "CACHE_FORMAT",
    "CACHE_VERSION",
    "JOINT_STATE_LAYOUT",
    "PairCache",
    "default_cache_dir",
    "hash_fields",
    "key_fields",
    "pair_cache_key",
    "verifier_source_hash",
    "verifier_sources",
]

CACHE_FORMAT = "rebar-pair-cache"
CACHE_VERSION = 1
JOINT_STATE_LAYOUT = "agent-major joint state, per agent [x, y, vx, vy]; policies read all of it"
"""Part of every cache key: the input layout every policy sees (permutation-sensitive)."""

VERIFIER_ENTRY = "shield.verify.rebar"
"""The module that computes a pair (:func:`shield.verify.rebar.verify_pair`); the source hash
covers it and everything it imports."""
_PACKAGES = ("shield", "rebar_env")
_ROOT = Path(__file__).resolve().parents[2]  # the folder holding the shield/ and rebar_env/ trees


def _module_file(name: str) -> Path | None:
    """The source file of module ``name`` of our packages (``None``: not one of ours)."""
    parts = name.split(".")
    if parts[0] not in _PACKAGES:
        return None
    base = _ROOT.joinpath(*parts)
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def _imported(name: str, path: Path) -> set[str]:
    """The modules of our packages that the source of module ``name`` imports, anywhere in it."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            found.update(f"{mod}.{alias.name}" for alias in node.names)  # submodules
    return {m for m in found if _module_file(m) is not None}


def verifier_sources(entry: str = VERIFIER_ENTRY) -> list[Path]:
    """Every source file of ``shield``/``rebar_env`` that importing ``entry`` runs, sorted.

    Importing a module runs its packages' ``__init__`` files too, so those are followed as well.

    :param entry: the module to start from (default: the pair verifier).
    """
    todo, seen = [entry], {}
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(name)
        if path is None:
            continue
        seen[name] = path
        parents = [".".join(name.split(".")[:k]) for k in range(1, name.count(".") + 1)]
        todo.extend(parents)
        todo.extend(_imported(name, path))
    return sorted(set(seen.values()))


_source_hash: str | None = None


def verifier_source_hash() -> str:
    """sha256 of :func:`verifier_sources` (their paths relative to the package root and bytes).

    Computed once per process. Part of every cache key, so a cached pair is only reused by the
    very code that computed it; workers compare it with their parent's, so a run never mixes pairs
    computed by two versions of the verifier (e.g. when a source file is edited while a long run
    spawns its workers).
    """
    global _source_hash
    if _source_hash is None:
        digest = hashlib.sha256()
        for path in verifier_sources():
            digest.update(f"{path.relative_to(_ROOT).as_posix()}\0".encode())
            digest.update(path.read_bytes())
        _source_hash = digest.hexdigest()
    return _source_hash


def key_fields(
    system_hash: str,
    n_agents: int,
    i: int,
    j: int,
    policy_i: str,
    policy_j: str,
    directions: ArrayLike,
    options: VerifyOptions,
) -> dict[str, Any]:
    """The fields a pair's cache key hashes (written in the clear into its cache file)."""
    return {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        "verifier": verifier_source_hash(),
        "system_hash": system_hash,
        "n_agents": int(n_agents),
        "layout": JOINT_STATE_LAYOUT,
        "agents": [int(i), int(j)],
        "policies": [policy_i, policy_j],
        "directions": np.asarray(directions, dtype=np.float64).tolist(),
        "options": options.verify_kwargs(),
    }


def hash_fields(fields: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of ``fields``: the key."""
    blob = json.dumps(fields, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()


def pair_cache_key(
    system: MultiAgentSystem,
    networks: Sequence[ReLUNetwork],
    i: int,
    j: int,
    directions: ArrayLike,
    options: VerifyOptions,
) -> str:
    """The cache key of pair ``(i, j)``: sha256 of everything its result depends on.

    The fields are the system's content hash, the number of agents and the joint-state layout,
    the agent indices ``i`` and ``j`` (every policy reads the joint state in agent order, so the
    same two policies at other indices are a different problem), the sha256 of the policies of
    ``i`` and ``j`` (the only policies in the pair model), the directions (exact float64 values),
    every option of :class:`VerifyOptions`, and :func:`verifier_source_hash`.

    :param system: the system.
    :param networks: one policy per agent.
    :param i: first agent.
    :param j: second agent.
    :param directions: ``(K, 2)`` directions.
    :param options: the verification options.
    """
    fields = key_fields(
        system.content_hash(), system.n_agents, i, j, networks[i].sha256(), networks[j].sha256(),
        check_directions(directions), options,
    )  # fmt: skip
    return hash_fields(fields)


def default_cache_dir() -> Path:
    """``$REBAR_CACHE_DIR``, else ``$XDG_CACHE_HOME/rebar``, else ``~/.cache/rebar``."""
    if os.environ.get("REBAR_CACHE_DIR"):
        return Path(os.environ["REBAR_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "rebar"


class PairCache:
    """Finished pairs on disk, one JSON file per key (``<root>/pairs/<key[:2]>/<key>.json``).

    Every file holds the key's fields in the clear (what was verified: system hash, agents,
    policy hashes, directions, options) and the certificate's pair entry. Files are written
    atomically; a file that does not parse, whose fields do not hash to its name, whose MAC
    (module docstring) does not verify under this cache's key, or whose entry is not for the
    pair asked for, is a miss (and is overwritten by the next result).

    :param root: the cache folder (default :func:`default_cache_dir`).
    """

    def __init__(self, root: str | os.PathLike | None = None) -> None:
        self.root = Path(root) if root is not None else default_cache_dir()
        if self.root.exists() and not self.root.is_dir():
            raise ValueError(f"cache: {self.root} exists and is not a folder")
        self._key: bytes | None = None

    def _secret(self) -> bytes:
        """The MAC key ``<root>/key``: 32 random bytes, created ``0600`` on first use; a key file
        another user owns or others may read or write is refused (its MACs prove nothing)."""
        if self._key is not None:
            return self._key
        path = self.root / "key"
        self.root.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            pass
        else:
            with os.fdopen(fd, "wb") as fh:
                fh.write(secrets.token_bytes(32))
        info = os.stat(path)
        if info.st_uid != os.getuid() or info.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise ValueError(
                f"cache: key file {path} is not private to this user (mode "
                f"{stat.S_IMODE(info.st_mode):o}); delete it (the cache is then recomputed)"
            )
        key = path.read_bytes()
        if len(key) != 32:
            raise ValueError(f"cache: key file {path} is damaged; delete it")
        self._key = key
        return key

    def _mac(self, fields: dict[str, Any], pair: dict[str, Any]) -> str:
        blob = json.dumps({"key_fields": fields, "pair": pair}, sort_keys=True,
                          separators=(",", ":"), allow_nan=False)  # fmt: skip
        return hmac.new(self._secret(), blob.encode(), hashlib.sha256).hexdigest()

    def path(self, key: str) -> Path:
        """The file of ``key``."""
        if len(key) != 64 or any(ch not in "0123456789abcdef" for ch in key):
            raise ValueError(f"cache: {key!r} is not a sha256 hex key")
        return self.root / "pairs" / key[:2] / f"{key}.json"

    def get(self, key: str, agents: tuple[int, int]) -> dict[str, Any] | None:
        """The cached pair entry (its JSON form) of ``key`` (``None`` on a miss).

        :param key: from :func:`pair_cache_key`.
        :param agents: the pair the caller expects (checked against the entry).
        """
        path = self.path(key)
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError, RecursionError):
            return None
        if (
            not isinstance(data, dict)
            or data.get("format") != CACHE_FORMAT
            or data.get("version") != CACHE_VERSION
            or not isinstance(data.get("key_fields"), dict)
            or hash_fields(data["key_fields"]) != key
            or not isinstance(data.get("pair"), dict)
            or data["pair"].get("agents") != [int(agents[0]), int(agents[1])]
            or not isinstance(data.get("mac"), str)
        ):
            return None
        try:
            mac = self._mac(data["key_fields"], data["pair"])
        except (TypeError, ValueError):
            return None
        if not hmac.compare_digest(mac, data["mac"]):
            return None  # edited, or written under another key: a miss
        return data["pair"]

    def put(self, key: str, fields: dict[str, Any], entry: PairEntry) -> Path:
        """Store a finished pair atomically.

        :param key: the key (must be the hash of ``fields``).
        :param fields: the key's fields (:func:`key_fields`, written in the clear).
        :param entry: the certificate's pair entry.
        """
        if hash_fields(fields) != key:
            raise ValueError("cache: the key is not the hash of its fields")
        path = self.path(key)
        data = {"format": CACHE_FORMAT, "version": CACHE_VERSION, "key": key,
                "key_fields": fields, "pair": entry.to_dict()}  # fmt: skip
        data["mac"] = self._mac(fields, data["pair"])

        def write(tmp: str) -> None:
            with open(tmp, "w") as fh:
                json.dump(data, fh, indent=1, allow_nan=False)
                fh.write("\n")

        atomic_write(path, write, suffix=".json")
        return path

    def __repr__(self) -> str:
        return f"PairCache({str(self.root)!r})"
