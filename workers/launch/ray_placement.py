"""What a Ray run needs, where each actor may go, and, when some actor is not placed, the one
line that says why (`workers.launch.ray_launcher`). Pure functions over ``ray.nodes()``-shaped
dicts, so the rules are tested without a cluster.

The placement rules:

- the parameter server: ``server_cpus`` CPUs on the driver's node (its run directory is the
  driver's);
- each A3C worker: ``worker_cpus`` CPUs; when a demonstrator label is named, only on nodes
  *without* that label (the labelled nodes' CPUs are the planners'), filled by the most
  CPUs left after what this run has already put there;
- each demonstrator: ``worker_cpus`` CPUs plus a sliver (`LABEL_SHARE`) of the label
  resource when one is named, so Ray puts it only on a labelled node.

Ray's CPUs are a scheduling count, not a limit: Ray neither pins nor caps a process. The
defaults (`DEFAULT_SERVER_CPUS`, `DEFAULT_WORKER_CPUS`) are half a CPU each, which places the
README-sized run (server, 2 A3C workers, 1 demonstrator: 0.5 + 3 x 0.5 = 2 CPUs) on a 2-CPU
machine, where the local launcher runs the same four processes on two cores.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

DEFAULT_SERVER_CPUS = 0.5
DEFAULT_WORKER_CPUS = 0.5
DEFAULT_PLACEMENT_TIMEOUT_S = 30.0
LABEL_SHARE = 0.001
"""A demonstrator's claim on the label resource: tiny, so any number fit on a labelled node
(its CPUs are what limits how many run there)."""
_EPS = 1e-9
# Resources every Ray node reports that no actor of ours asks for: left out of the reports.
_NOT_ASKED = ("memory", "object_store_memory")


@dataclass(frozen=True)
class ActorNeed:
    """One actor of the run and the Ray resources it asks for."""

    name: str
    """``server``, ``a3c-0``, ``demo-0``, ..."""
    role: str
    """``server``, ``a3c`` or ``demonstrator``."""
    resources: Mapping[str, float] = field(default_factory=dict)


def check_cpus(value: float, what: str, zero_ok: bool) -> float:
    """``value`` as a Ray CPU share, or ValueError: Ray takes fractions below one or whole
    numbers above it (``1.5`` CPUs is refused by Ray itself, later and less clearly)."""
    if value != value or value < 0 or (value == 0 and not zero_ok):
        raise ValueError(f"{what} must be {'>= 0' if zero_ok else '> 0'}, not {value}")
    if value > 1 and value != int(value):
        raise ValueError(f"{what} must be a fraction below 1 or a whole number (Ray's rule), "
                         f"not {value}")
    return float(value)


def run_needs(workers: int, demonstrators: int, server_cpus: float, worker_cpus: float,
              label: str | None) -> list[ActorNeed]:
    """Every actor of the run with its resources, the server first."""
    needs = [ActorNeed("server", "server", {"CPU": server_cpus} if server_cpus else {})]
    needs += [ActorNeed(f"a3c-{i}", "a3c", {"CPU": worker_cpus}) for i in range(workers)]
    demo = {"CPU": worker_cpus, **({label: LABEL_SHARE} if label else {})}
    needs += [ActorNeed(f"demo-{i}", "demonstrator", dict(demo)) for i in range(demonstrators)]
    return needs


def add_up(resources: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """The sum of resource maps, key by key."""
    total: dict[str, float] = {}
    for res in resources:
        for key, amount in res.items():
            total[key] = total.get(key, 0.0) + float(amount)
    return total


def live_nodes(nodes: Iterable[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The nodes of ``ray.nodes()`` that are alive."""
    return [n for n in nodes if n.get("Alive")]


def schedulable(node: Mapping[str, Any]) -> dict[str, float]:
    """A node's resources that actors of this run may ask for: CPUs and custom resources
    (Ray's memory, object store and ``node:`` markers left out)."""
    return {k: float(v) for k, v in node.get("Resources", {}).items()
            if k not in _NOT_ASKED and not k.startswith("node:")}


def cluster_has(nodes: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    """The schedulable resources of the live nodes in all."""
    return add_up(schedulable(n) for n in live_nodes(nodes))


def short_of(need: Mapping[str, float], have: Mapping[str, float]) -> dict[str, float]:
    """What ``have`` lacks against ``need``, resource by resource (nothing when it is enough)."""
    return {k: v - have.get(k, 0.0) for k, v in need.items() if v - have.get(k, 0.0) > _EPS}


def fmt_resources(res: Mapping[str, float]) -> str:
    """``0.5 CPU, 0.001 planner`` (``nothing`` when empty)."""
    parts = [f"{_num(v)} {k}" for k, v in sorted(res.items(), key=lambda kv: (kv[0] != "CPU",
                                                                               kv[0]))]
    return ", ".join(parts) if parts else "nothing"


def _num(x: float) -> str:
    return f"{x:.3f}".rstrip("0").rstrip(".") if x != int(x) else str(int(x))


def has_label(node: Mapping[str, Any], label: str | None) -> bool:
    return label is not None and node.get("Resources", {}).get(label, 0.0) > 0


def choose_a3c_node(nodes: Sequence[Mapping[str, Any]], label: str | None,
                    claimed: Mapping[str, float]) -> str | None:
    """The node an A3C worker is pinned to when a demonstrator label is named: among the live
    nodes without the label, the one with the most CPUs left after ``claimed`` (CPUs this run
    already put on each node, by node id); ties go to the lower node id. ``None`` when no live
    node lacks the label."""
    free = [(n.get("Resources", {}).get("CPU", 0.0) - claimed.get(n["NodeID"], 0.0), n["NodeID"])
            for n in live_nodes(nodes) if not has_label(n, label)]
    if not free:
        return None
    return min(free, key=lambda f: (-f[0], f[1]))[1]


def where_allowed(role: str, label: str | None) -> str:
    """Where an actor of ``role`` may go, in words."""
    if role == "server":
        return "the driver's node"
    if label is None:
        return "any node"
    return f"nodes with {label!r}" if role == "demonstrator" else f"nodes without {label!r}"


def unplaced_report(pending: Sequence[ActorNeed], needs: Sequence[ActorNeed],
                    nodes: Sequence[Mapping[str, Any]], waited_s: float,
                    label: str | None, free_now: Mapping[str, float] | None = None) -> str:
    """The one line that says which actors Ray has not placed after ``waited_s`` and what the
    cluster lacks against what the run needs."""
    who = ", ".join(f"{a.name} ({fmt_resources(a.resources)})" for a in pending)
    need = add_up(a.resources for a in needs)
    have = cluster_has(nodes)
    have_shown = {k: have.get(k, 0.0) for k in need}
    n_live = len(live_nodes(nodes))
    line = (f"not placed after {waited_s:.0f} s: {who}; the run needs {fmt_resources(need)}, "
            f"the cluster ({n_live} live node{'s' if n_live != 1 else ''}) has "
            f"{fmt_resources(have_shown)}")
    lack = short_of(need, have)
    if lack:
        return f"{line}: short of {fmt_resources(lack)}"
    rules = sorted({f"{a.role}: {where_allowed(a.role, label)}" for a in pending})
    line += (f": enough in all, but not where these actors may go ({'; '.join(rules)}) or "
             f"held by other jobs")
    if free_now is not None:
        line += f" (free now: {fmt_resources({k: free_now.get(k, 0.0) for k in need})})"
    return line


def early_shortfall(needs: Sequence[ActorNeed], nodes: Sequence[Mapping[str, Any]]) -> str | None:
    """Before anything starts: the line that says the cluster's totals cannot hold the run
    (``None`` when they can; they may still not fit node by node)."""
    need = add_up(a.resources for a in needs)
    lack = short_of(need, cluster_has(nodes))
    if not lack:
        return None
    return (f"the run needs {fmt_resources(need)} but the cluster has "
            f"{fmt_resources({k: cluster_has(nodes).get(k, 0.0) for k in need})}: short of "
            f"{fmt_resources(lack)}")
