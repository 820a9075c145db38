"""Verifiable ReLU policies: torch MLPs <-> :class:`shield.network.ReLUNetwork`, files, policy sets.

A policy is an MLP of ``Linear`` and ``ReLU`` layers only, ``u = W_L relu(... relu(W_0 y + b_0))
+ b_L``, clipped to the control box U by whoever applies it. On disk it is what the verifier reads:
``agent_<i>.npz`` holding ``W0, b0, W1, b1, ...`` (torch ``Linear`` layout, via
:func:`shield.network.save_network`) plus an optional ``agent_<i>.json`` beside it (architecture,
scenario, agent, expert, data size, losses, and the ``sha256`` of the weights). The same
networks as ONNX graphs (``agent_<i>.onnx``, :mod:`shield.onnx`, written by
:func:`export_policies`) load the same way and hash the same.

A *policy directory* holds one file per agent. :func:`load_policy_set` reads our own layout
(``agent_0.npz ... agent_{N-1}.npz``, or ``.onnx``) and the paper's released one
(``avoid_agent_1.npz ...`` or ``avoid_agent_<k>_<epoch>.npz``, 1-based agents; the latest common
epoch unless one is asked for), and returns a :class:`PolicySet`: a callable
``(B, N, D) -> (B, N, 2)`` like the experts.

torch is imported by the functions that convert torch modules, not by this module, so loading
and exporting policy files does not load it.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rebar_env.system import MultiAgentSystem
from shield.network import POLICY_SUFFIXES, ReLUNetwork, load_network, save_network
from training.io import write_json

if TYPE_CHECKING:
    import torch
    from torch import nn

__all__ = [
    "FORMAT",
    "ego_transform",
    "export_policies",
    "fold_input_affine",
    "PolicySet",
    "load_policy",
    "load_policy_set",
    "make_mlp",
    "module_to_network",
    "network_to_module",
    "policy_files",
    "policy_paths",
    "save_policy",
]

FORMAT = "rebar-relu-policy/1"
"""The ``format`` field of a policy's JSON sidecar."""

_OURS = re.compile(r"^agent_(\d+)\.(npz|onnx)$")
_PAPER = re.compile(r"^avoid_agent_(\d+)(?:_(\d+))?\.(npz|onnx)$")


# -- torch <-> ReLUNetwork ----------------------------------------------------------------------
def make_mlp(
    input_dim: int,
    hidden_sizes: Sequence[int],
    output_dim: int = 2,
    dtype: torch.dtype | None = None,
) -> nn.Sequential:
    """``Linear, ReLU, Linear, ReLU, ..., Linear``: the only architecture the verifier accepts.

    :param input_dim: size of the input (the joint state, ``N * 4``).
    :param hidden_sizes: width of each hidden layer, e.g. ``[10, 10]``.
    :param output_dim: size of the output (the control, 2).
    :param dtype: parameter dtype (``None``: float64, so the ``.npz`` holds exactly what trained).
    """
    import torch
    from torch import nn

    dtype = torch.float64 if dtype is None else dtype
    sizes = [int(input_dim), *(int(h) for h in hidden_sizes), int(output_dim)]
    if any(s < 1 for s in sizes):
        raise ValueError(f"hidden_sizes: every layer needs at least one unit, got {sizes}")
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[k], sizes[k + 1], dtype=dtype))
        if k < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _flatten(module: nn.Module) -> list[nn.Module]:
    from torch import nn

    if isinstance(module, nn.Sequential):
        return [m for child in module for m in _flatten(child)]
    return [module]


def module_to_network(module: nn.Module, source: str = "<torch>") -> ReLUNetwork:
    """Extract the ``W, b`` arrays of a ``Linear``/``ReLU`` MLP (``Identity``/``Flatten`` skipped).

    :param module: an ``nn.Sequential`` (possibly nested) or a single ``nn.Linear``.
    :param source: name used in error messages.
    :raises ValueError: a layer other than ``Linear``/``ReLU``, two ``Linear`` without a ``ReLU``
        between them, a ``ReLU`` after the last ``Linear``, or a ``Linear`` without bias.
    """
    import torch
    from torch import nn

    weights: list[NDArray[np.float64]] = []
    biases: list[NDArray[np.float64]] = []
    pending_relu = False
    for k, layer in enumerate(_flatten(module)):
        if isinstance(layer, (nn.Identity, nn.Flatten)):
            continue
        if isinstance(layer, nn.Linear):
            if weights and not pending_relu:
                raise ValueError(f"{source}: layer {k}: two Linear layers without a ReLU between")
            if layer.bias is None:
                raise ValueError(f"{source}: layer {k}: Linear without bias is not supported")
            weights.append(layer.weight.detach().cpu().to(torch.float64).numpy().copy())
            biases.append(layer.bias.detach().cpu().to(torch.float64).numpy().copy())
            pending_relu = False
        elif isinstance(layer, nn.ReLU):
            if not weights or pending_relu:
                raise ValueError(f"{source}: layer {k}: ReLU must follow a Linear layer")
            pending_relu = True
        else:
            raise ValueError(
                f"{source}: layer {k} is {type(layer).__name__}; a verifiable policy has only "
                "Linear and ReLU layers"
            )
    if not weights:
        raise ValueError(f"{source}: no Linear layer found")
    if pending_relu:
        raise ValueError(f"{source}: ends with a ReLU; the last layer must be Linear")
    return ReLUNetwork(tuple(weights), tuple(biases), source=source)


def network_to_module(net: ReLUNetwork, dtype: torch.dtype | None = None) -> nn.Sequential:
    """The torch MLP with exactly ``net``'s weights (float64 unless asked otherwise).

    :param net: the network.
    :param dtype: parameter dtype (``None``: float64).
    """
    import torch
    from torch import nn

    dtype = torch.float64 if dtype is None else dtype
    sizes = [net.input_dim, *net.hidden_sizes, net.output_dim]
    module = make_mlp(sizes[0], sizes[1:-1], sizes[-1], dtype=dtype)
    linears = [m for m in module if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for lin, w, b in zip(linears, net.weights, net.biases, strict=True):
            lin.weight.copy_(torch.as_tensor(w, dtype=dtype))
            lin.bias.copy_(torch.as_tensor(b, dtype=dtype))
    return module


# -- files --------------------------------------------------------------------------------------
def save_policy(
    policy: ReLUNetwork | nn.Module, path: str | os.PathLike, **metadata: Any
) -> ReLUNetwork:
    """Write ``path`` (``.npz``, the verifier's format) and its JSON sidecar, both atomically.

    :param policy: a :class:`ReLUNetwork` or a ``Linear``/``ReLU`` torch module.
    :param path: the ``.npz`` file; the JSON goes to the same name with ``.json``.
    :param metadata: extra JSON fields (scenario, agent, expert, data size, losses, ...).
    :return: the saved network (its ``sha256()`` is in the JSON).
    """
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: a policy file must end in .npz")
    net = policy if isinstance(policy, ReLUNetwork) else module_to_network(policy, str(path))
    save_network(net, path)
    meta = {
        "format": FORMAT,
        "weights": path.name,
        "architecture": {
            "input_dim": net.input_dim,
            "hidden_sizes": net.hidden_sizes,
            "output_dim": net.output_dim,
            "activation": "relu",
            "layers": "Linear,ReLU,...,Linear",
        },
        "sha256": net.sha256(),
        **metadata,
    }
    write_json(path.with_suffix(".json"), meta)
    return net


def load_policy(
    path: str | os.PathLike, input_dim: int | None = None, output_dim: int | None = 2
) -> tuple[ReLUNetwork, dict[str, Any] | None]:
    """Load one policy file and check its JSON sidecar if it has one.

    :param path: the policy file (``.npz`` or ``.onnx``).
    :param input_dim: the input size the scenario needs (checked).
    :param output_dim: the control size (checked unless ``None``).
    :return: the network and the sidecar's content (``None`` without sidecar).
    :raises FileNotFoundError: no such file.
    :raises ValueError: not a ReLU policy, wrong sizes, or a sidecar that disagrees with the
        weights (activation other than ReLU, different architecture or sha256).
    """
    path = Path(path)
    net = load_network(path, input_dim=input_dim)
    if output_dim is not None and net.output_dim != output_dim:
        raise ValueError(
            f"{path}: the policy gives {net.output_dim} outputs but a control has {output_dim}"
        )
    side = path.with_suffix(".json")
    meta: dict[str, Any] | None = None
    if side.is_file():
        try:
            meta = json.loads(side.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{side}: not valid JSON ({err})") from None
        arch = meta.get("architecture", {})
        act = arch.get("activation", "relu")
        if str(act).lower() != "relu":
            raise ValueError(f"{side}: activation {act!r}; only ReLU policies can be verified")
        hidden = arch.get("hidden_sizes")
        if hidden is not None and list(hidden) != net.hidden_sizes:
            raise ValueError(
                f"{side}: says hidden sizes {hidden} but {path.name} has {net.hidden_sizes}"
            )
        digest = meta.get("sha256")
        if digest is not None and digest != net.sha256():
            raise ValueError(
                f"{side}: sha256 does not match the weights in {path.name} (file changed?)"
            )
    return net, meta


def policy_paths(
    directory: str | os.PathLike, n_agents: int, epoch: int | None = None
) -> list[Path]:
    """The per-agent policy files of a directory, in agent order.

    Our layout ``agent_0.npz ...`` wins; otherwise the paper's ``avoid_agent_<k>[_<epoch>].npz``
    (1-based ``k``; the highest epoch every agent has, unless ``epoch`` is given). A directory is
    read in one format: its ``.npz`` policy files if it has any, otherwise its ``.onnx`` ones
    (``agent_0.onnx ...``, as :func:`export_policies` writes them).

    :param directory: the policy directory.
    :param n_agents: how many agents the scenario has.
    :param epoch: which epoch of the paper's layout to take.
    :raises FileNotFoundError: no such directory or a missing agent.
    :raises ValueError: more policies than agents.
    """
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"policy directory not found: {d}")
    found = policy_files(d)
    suffix = found[0].suffix if found else POLICY_SUFFIXES[0]
    names = [f.name for f in found if f.suffix == suffix]
    ours = {int(m.group(1)): d / n for n in names if (m := _OURS.match(n))}
    if ours:
        extra = sorted(i for i in ours if i >= n_agents)
        if extra:
            raise ValueError(
                f"{d}: has policies for agents {extra} but the scenario has {n_agents} agents"
            )
        missing = [f"agent_{i}{suffix}" for i in range(n_agents) if i not in ours]
        if missing:
            raise FileNotFoundError(f"{d}: missing {', '.join(missing)}")
        return [ours[i] for i in range(n_agents)]
    paper: dict[int, dict[int | None, Path]] = {}
    for n in names:
        if m := _PAPER.match(n):
            ep = None if m.group(2) is None else int(m.group(2))
            paper.setdefault(int(m.group(1)), {})[ep] = d / n
    if not paper:
        raise FileNotFoundError(
            f"{d}: no policy files (expected agent_0.npz ... agent_{n_agents - 1}.npz)"
        )
    extra = sorted(k for k in paper if not 1 <= k <= n_agents)
    if extra:
        raise ValueError(
            f"{d}: has policies for agents {extra} (1-based) but the scenario has {n_agents}"
        )
    missing = [k for k in range(1, n_agents + 1) if k not in paper]
    if missing:
        raise FileNotFoundError(f"{d}: missing avoid_agent_{missing[0]}*{suffix}")
    if epoch is None:
        common = set.intersection(*(set(paper[k]) for k in range(1, n_agents + 1)))
        if not common:
            raise FileNotFoundError(f"{d}: no epoch that every agent has")
        epoch = max(common, key=lambda e: -1 if e is None else e)
    out = []
    for k in range(1, n_agents + 1):
        if epoch not in paper[k]:
            have = sorted(e for e in paper[k] if e is not None)
            raise FileNotFoundError(f"{d}: no epoch {epoch} for agent {k} (has {have})")
        out.append(paper[k][epoch])
    return out


def policy_files(directory: str | os.PathLike) -> list[Path]:
    """Every file of a directory named like a policy (``agent_<i>`` or
    ``avoid_agent_<k>[_<epoch>]``, ``.npz`` or ``.onnx``): the ``.npz`` ones first, each format
    sorted by name.

    :param directory: the policy directory.
    :raises FileNotFoundError: no such directory.
    """
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"policy directory not found: {d}")
    names = sorted(p.name for p in d.iterdir() if _OURS.match(p.name) or _PAPER.match(p.name))
    return [d / n for suffix in POLICY_SUFFIXES for n in names if n.endswith(suffix)]


def export_policies(
    sources: Sequence[str | os.PathLike], out_dir: str | os.PathLike, suffix: str = ".onnx"
) -> list[tuple[Path, Path, str]]:
    """Write policy files in another format (ONNX by default), each checked by loading it back.

    Every source is a policy file or a directory (all its policy files, :func:`policy_files`);
    each network goes to ``out_dir / <its name><suffix>``, and its JSON sidecar, if it has one,
    beside it with ``weights`` naming the new file (unless ``out_dir`` is the sidecar's own
    folder: its ``sha256`` holds for both files). The written file is read back and must give
    the same weights (the same ``sha256``), so a certificate of the source certifies it.

    :param sources: policy files and policy directories.
    :param out_dir: the output folder (created if needed).
    :param suffix: the output format, ``".onnx"`` or ``".npz"``.
    :return: ``(source, written file, sha256)`` per network.
    :raises FileNotFoundError: a missing file or directory, or a directory without policies.
    :raises ValueError: an unknown suffix, two sources of the same name, or a bad policy file.
    """
    if suffix not in POLICY_SUFFIXES:
        raise ValueError(f"suffix: expected one of {POLICY_SUFFIXES}, got {suffix!r}")
    files: list[Path] = []
    for src in sources:
        src = Path(src)
        if src.is_dir():
            found = policy_files(src)
            if not found:
                raise FileNotFoundError(f"{src}: no policy files (agent_<i>.npz, ...)")
            files += found
        elif src.is_file():
            files.append(src)
        else:
            raise FileNotFoundError(f"policy file not found: {src}")
    out = Path(out_dir)
    targets: dict[Path, Path] = {}
    for f in files:
        target = out / (f.stem + suffix)
        if target in targets:
            raise ValueError(f"{f} and {targets[target]} would both be written to {target}")
        if target.resolve() == f.resolve():
            raise ValueError(f"{f}: is already {suffix}; choose another output folder")
        targets[target] = f
    written = []
    for target, f in targets.items():
        net = load_network(f)
        save_network(net, target)
        digest = net.sha256()
        if load_network(target).sha256() != digest:
            raise ValueError(f"{target}: does not load back to the weights of {f}")
        side = f.with_suffix(".json")
        if side.is_file() and side.resolve() != target.with_suffix(".json").resolve():
            try:
                meta = json.loads(side.read_text())
            except json.JSONDecodeError as err:
                raise ValueError(f"{side}: not valid JSON ({err})") from None
            write_json(target.with_suffix(".json"), {**meta, "weights": target.name})
        written.append((f, target, digest))
    return written


@dataclass(frozen=True, eq=False)
class PolicySet:
    """One ReLU policy per agent, applied like an expert: ``(B, N, D) -> (B, N, 2)`` inside U.

    :param networks: agent ``i``'s network is ``networks[i]``.
    :param u_low: lower control limits ``(N, 2)``.
    :param u_high: upper control limits ``(N, 2)``.
    :param sources: where each network came from.
    :param metadata: each network's JSON sidecar (``None`` if it had none).
    """

    networks: tuple[ReLUNetwork, ...]
    u_low: NDArray[np.float64]
    u_high: NDArray[np.float64]
    sources: tuple[str, ...] = ()
    metadata: tuple[dict[str, Any] | None, ...] = field(default=())

    @classmethod
    def for_system(
        cls, networks: Sequence[ReLUNetwork], system: MultiAgentSystem, **kw: Any
    ) -> PolicySet:
        """A policy set with the control limits of ``system`` (sizes checked).

        :param networks: one network per agent.
        :param system: the system description.
        """
        if len(networks) != system.n_agents:
            raise ValueError(
                f"networks: {len(networks)} policies for a system of {system.n_agents} agents"
            )
        for i, net in enumerate(networks):
            if net.input_dim != system.joint_state_dim or net.output_dim != system.control_dim:
                raise ValueError(
                    f"{net.source}: agent {i}'s policy maps {net.input_dim} -> {net.output_dim}, "
                    f"the scenario needs {system.joint_state_dim} -> {system.control_dim}"
                )
        kw.setdefault("sources", tuple(n.source for n in networks))
        return cls(tuple(networks), system.u_low.copy(), system.u_high.copy(), **kw)

    @property
    def n_agents(self) -> int:
        """Number of agents."""
        return len(self.networks)

    def sha256(self) -> list[str]:
        """The weight hash of every agent's network."""
        return [n.sha256() for n in self.networks]

    def agent_policy(self, i: int) -> Callable[[ArrayLike], NDArray[np.float64]]:
        """Agent ``i``'s policy ``(B, D) -> (B, 2)``, clipped to its U.

        :param i: the agent.
        """
        net, lo, hi = self.networks[i], self.u_low[i], self.u_high[i]

        def policy(obs: ArrayLike) -> NDArray[np.float64]:
            return np.clip(net(obs), lo, hi)

        return policy

    def __call__(self, obs: ArrayLike) -> NDArray[np.float64]:
        """Controls for observations ``(B, N, D)`` (agent ``i`` sees ``obs[:, i]``) or ``(N, D)``.

        :param obs: the observations.
        :return: controls ``(B, N, 2)`` (or ``(N, 2)``) clipped to U.
        """
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim < 2 or obs.shape[-2] != self.n_agents:
            raise ValueError(
                f"obs: expected shape (B, {self.n_agents}, D) or ({self.n_agents}, D), "
                f"got {obs.shape}"
            )
        out = np.stack([net(obs[..., i, :]) for i, net in enumerate(self.networks)], axis=-2)
        return np.clip(out, self.u_low, self.u_high)


def load_policy_set(
    path: str | os.PathLike | Sequence[str | os.PathLike],
    system: MultiAgentSystem,
    epoch: int | None = None,
) -> PolicySet:
    """Load a policy directory (or a list of files, one per agent) for ``system``.

    :param path: a directory (see :func:`policy_paths`) or one ``.npz`` (or ``.onnx``) per
        agent.
    :param system: the scenario's system description (sizes and control limits).
    :param epoch: the epoch to take from the paper's ``avoid_agent_<k>_<epoch>.npz`` layout.
    :raises FileNotFoundError: missing directory or file.
    :raises ValueError: a bad policy file (the message names it).
    """
    if isinstance(path, (str, os.PathLike)):
        files = policy_paths(path, system.n_agents, epoch)
    else:
        files = [Path(p) for p in path]
    nets, metas = [], []
    for f in files:
        net, meta = load_policy(f, input_dim=system.joint_state_dim, output_dim=system.control_dim)
        nets.append(net)
        metas.append(meta)
    return PolicySet.for_system(nets, system, metadata=tuple(metas))


def fold_input_affine(
    net: ReLUNetwork, matrix: ArrayLike, offset: ArrayLike, source: str | None = None
) -> ReLUNetwork:
    """The network ``y -> net(matrix @ y + offset)``, with the affine map folded into layer 0.

    Used to export policies trained on transformed inputs (standardised, ego-centric) as plain
    ReLU networks of the joint state: ``W0' = W0 M``, ``b0' = b0 + W0 o``. Exact up to rounding.

    :param net: the network on transformed inputs.
    :param matrix: ``M``, shape ``(net.input_dim, D)``.
    :param offset: ``o``, shape ``(net.input_dim,)``.
    :param source: the new network's name (default: ``net.source``).
    """
    m = np.asarray(matrix, dtype=np.float64)
    o = np.asarray(offset, dtype=np.float64).reshape(-1)
    if m.ndim != 2 or m.shape[0] != net.input_dim or o.shape != (net.input_dim,):
        raise ValueError(
            f"fold_input_affine: need M ({net.input_dim}, D) and o ({net.input_dim},), got "
            f"{m.shape} and {o.shape}"
        )
    w0, b0 = net.weights[0], net.biases[0]
    return ReLUNetwork(
        (w0 @ m, *net.weights[1:]),
        (b0 + w0 @ o, *net.biases[1:]),
        source=net.source if source is None else source,
    )


def ego_transform(goals: ArrayLike, agent: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The affine map ``z = M y + o`` from the joint state to agent ``agent``'s ego view.

    ``z = [p_i - g_i, v_i, (p_j - p_i, v_j) for j != i in agent order]``: own position relative to
    own goal, then every other agent relative to it. A network shared by all agents (parameter
    sharing) sees this view, so it can tell the agents apart; composed with the map it is again a
    plain ReLU network of the joint state (:func:`fold_input_affine`), which the verifier reads.

    :param goals: goal positions ``(N, 2)``.
    :param agent: the agent ``i``.
    :return: ``M`` ``(4N, 4N)`` and ``o`` ``(4N,)``.
    """
    g = np.asarray(goals, dtype=np.float64)
    n = g.shape[0]
    if not 0 <= agent < n:
        raise ValueError(f"agent: {agent} out of range for {n} agents")
    d = 4 * n
    m = np.zeros((d, d))
    o = np.zeros(d)
    eye2 = np.eye(2)
    m[0:2, 4 * agent : 4 * agent + 2] = eye2
    m[2:4, 4 * agent + 2 : 4 * agent + 4] = eye2
    o[0:2] = -g[agent]
    row = 4
    for j in range(n):
        if j == agent:
            continue
        m[row : row + 2, 4 * j : 4 * j + 2] = eye2
        m[row : row + 2, 4 * agent : 4 * agent + 2] -= eye2
        m[row + 2 : row + 4, 4 * j + 2 : 4 * j + 4] = eye2
        row += 4
    return m, o
