"""``pi-a3c train --launcher ray``: the processes of a `workers.launch.supervisor` run,
placed as Ray actors on a Ray cluster, with ZeroMQ still the data path.

Ray only places and restarts processes here: the parameter server actor binds its ZeroMQ
sockets as a local run's server does, each worker actor runs the same `Worker` loop against
that endpoint, and the driver (the ``train`` command) reads the same stats socket for its
progress lines. So the protocol, the run directory, checkpoints, metrics and ``pi-a3c
stats`` are those of a local run. (Ray pickles the actors' constructor arguments on its own
control plane; nothing on this project's wire is pickled.)

- Where each actor may go, and what it asks for, is `workers.launch.ray_placement`'s: the
  server on the driver's node (its run directory is the driver's), demonstrators only on
  nodes with the label resource when one is named, A3C workers then only on nodes without
  it. When the server binds a wildcard address (``tcp://0.0.0.0:*``, for workers on other
  nodes) its endpoint is advertised with that node's IP address.
- Placement is checked, not hoped for: every actor reports its node, pid and resources once
  Ray has placed it (a line each). An actor not placed within ``placement_timeout_s`` ends
  the run with one line saying which actors wait and what the cluster lacks
  (`workers.launch.ray_placement.unplaced_report`), unless ``allow_partial``: then the run
  goes on and the progress lines count live, pending and lost actors.
- A worker actor that dies (its process killed, its node lost) is started again after the
  supervisor's growing delay, up to ``max_restarts``; its run method returning ends the slot.
- A server actor that dies (or stops serving) is started again as the local supervisor
  restarts its server: on the same node and the same bound addresses, from the run's newest
  checkpoint, after the same growing delay, up to ``max_restarts``, with the training time the
  launcher last read (`supervisor.ServerReadings`); the workers reconnect by themselves, and
  the updates lost are said and kept in ``stopped.json``.
  A restarted actor that cannot be placed (its node was the only one with the label) is
  reported after the same bound, and the run goes on without it until a node can take it.
- The run stops at ``duration_s``, at ``max_frames``, on Ctrl-C or SIGTERM, promptly: pending
  actors are killed at once, running workers get `STOP_GRACE_S` to finish their rollout,
  then the server writes its final checkpoint. The time the stop took is printed and kept in
  ``RUN_DIR/stopped.json`` (``stop_s``).

``ray.init(address)`` is called unless Ray is initialised already (a test's local cluster);
``address=None`` starts a Ray instance on this machine.
"""
from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..config import TrainConfig, with_start_paths
from .ray_placement import (DEFAULT_PLACEMENT_TIMEOUT_S, DEFAULT_SERVER_CPUS,
                            DEFAULT_WORKER_CPUS, ActorNeed, check_cpus, choose_a3c_node,
                            early_shortfall, fmt_resources, has_label, live_nodes, run_needs,
                            schedulable, unplaced_report)
from ..seeding import TRAIN_ORIGIN, worker_sequence
from .supervisor import (RESTART_BACKOFF_S, ServerReadings, TrainSummary, progress_line,
                         restart_config, restart_delay)

RESTART_MAX_S = RESTART_BACKOFF_S[1]
"""A worker that cannot be placed is tried again this often (the longest restart delay)."""
STOP_GRACE_S = 5.0
"""How long running workers get, once told to stop, to end their rollout before they are
killed (a demonstrator's rollout of MCTS moves takes a second or two)."""
SERVER_START_TIMEOUT_S = 120.0
"""Bound on the placed server actor's start: a cold torch import on a busy 2-core machine."""
SERVER_STOP_TIMEOUT_S = 30.0
SERVER_GONE_TIMEOUT_S = 10.0
"""Bound on the wait for a killed server actor to be gone before its restart binds its ports."""
_POLL_S = 0.2


@dataclass(frozen=True)
class RayOptions:
    """How ``train --launcher ray`` uses the cluster (the options of that name)."""

    address: str | None = None
    """The cluster (``HEAD:6379``, ``auto``); ``None`` starts Ray on this machine."""
    demonstrator_resource: str | None = None
    """Demonstrators only on nodes with this custom resource, A3C workers only elsewhere."""
    server_cpus: float = DEFAULT_SERVER_CPUS
    worker_cpus: float = DEFAULT_WORKER_CPUS
    placement_timeout_s: float = DEFAULT_PLACEMENT_TIMEOUT_S
    allow_partial: bool = False
    """Go on when some worker actors are not placed within the bound (the server must be)."""

    def __post_init__(self) -> None:
        check_cpus(self.server_cpus, "--server-cpus", zero_ok=True)
        check_cpus(self.worker_cpus, "--worker-cpus", zero_ok=False)
        if not self.placement_timeout_s > 0:
            raise ValueError(f"--placement-timeout must be > 0, not {self.placement_timeout_s}")


def _placement() -> dict[str, Any]:
    """Where this actor runs, as Ray placed it."""
    import ray

    ctx = ray.get_runtime_context()
    return {"pid": os.getpid(), "node": ctx.get_node_id(),
            "ip": ray.util.get_node_ip_address(), "resources": ctx.get_assigned_resources()}


class ServerActor:
    """The parameter server in a Ray actor: built and bound by ``start`` (not the constructor,
    so that ``placement`` answers as soon as Ray has placed it), served by a thread."""

    def __init__(self, config: TrainConfig, run_dir: str) -> None:
        self.config = config
        self.run_dir = run_dir
        self.server: Any = None
        self.thread: Any = None

    def placement(self) -> dict[str, Any]:
        return _placement()

    def start(self, uptime_at: tuple[float, float] | None = None) -> dict[str, Any]:
        """Bind and serve (``uptime_at`` as `ParameterServer` takes it, for a restart). The
        endpoints as other nodes reach them (a wildcard host becomes this node's IP), the
        addresses bound (a restart binds them again), the version and the epoch."""
        import logging
        import threading

        import ray
        import torch

        from .supervisor import make_server

        torch.set_num_threads(1)
        logging.basicConfig(level=logging.INFO)
        Path(self.run_dir, "logs").mkdir(parents=True, exist_ok=True)
        self.server = make_server(self.config, self.run_dir, uptime_at)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True,
                                       name="parameter-server")
        self.thread.start()
        here = ray.util.get_node_ip_address()

        def public(endpoint: str | None) -> str | None:
            if endpoint is None:
                return None
            for wildcard in ("tcp://0.0.0.0:", "tcp://*:", "tcp://[::]:"):
                if endpoint.startswith(wildcard):
                    return f"tcp://{here}:{endpoint[len(wildcard):]}"
            return endpoint
        return {"endpoint": public(self.server.endpoint),
                "stats_endpoint": public(self.server.stats_endpoint),
                "bound": self.server.endpoint, "stats_bound": self.server.stats_endpoint,
                "version": self.server.version, "epoch": self.server.epoch}

    def serving(self) -> None:
        """Returns when the server stops serving (the launcher holds this call: its
        failure says the actor died)."""
        while self.thread.is_alive():
            self.thread.join(timeout=1.0)

    def stop(self) -> dict[str, Any]:
        """Stop serving, write the final checkpoint and metrics; returns the final stats."""
        self.server.stop()
        self.thread.join(timeout=SERVER_STOP_TIMEOUT_S - 5)
        snap = self.server.snapshot()
        self.server.close()
        return snap


class WorkerActor:
    """One worker of one role in a Ray actor (two threads: ``run`` and ``stop``)."""

    def __init__(self, config: TrainConfig, role: str, worker_id: str, endpoint: str,
                 seed: Any, log_path: str) -> None:
        self.args = (config, role, worker_id, endpoint, seed)
        self.log_path = log_path
        self._stop = False

    def placement(self) -> dict[str, Any]:
        return _placement()

    def run(self) -> dict[str, Any]:
        import sys

        import torch

        from ..worker import Worker

        torch.set_num_threads(1)
        try:  # the run directory is the driver's: reachable on its node, maybe not elsewhere
            sink = open(self.log_path, "a", buffering=1)
        except OSError:
            sink = sys.stderr

        def log(line: str) -> None:
            print(line, file=sink, flush=True)
        config, role, worker_id, endpoint, seed = self.args
        with Worker(config, role, worker_id, endpoint, seed, log=log) as worker:
            log(f"{worker_id}: {role} worker (pid {os.getpid()}, Ray actor, {worker.arithmetic})"
                f" -> {endpoint}")
            summary = worker.run(lambda: self._stop)
        log(f"{worker_id}: stopped after {summary.updates} updates")
        return {"updates": summary.updates, "frames": summary.frames}

    def stop(self) -> None:
        self._stop = True


@dataclass
class _Slot:
    """One worker of the run and the Ray actor that currently holds it."""

    need: ActorNeed
    actor: Any = None
    ref: Any = None
    """The actor's ``run`` call (resolves when it returns or the actor dies)."""
    placing: Any = None
    """The actor's ``placement`` call, until it answers."""
    placed: dict[str, Any] | None = None
    placed_once: bool = False
    """Placed at least once (a later death and restart is not a placement failure)."""
    created_at: float = 0.0
    pinned_node: str | None = None
    restarts: int = 0
    restart_at: float | None = None
    done: bool = False
    lost: bool = False
    reported: bool = False
    """Its wait for placement was reported (said once per wait)."""
    refused: bool = False
    """Ray refused to schedule it (said once until it is placed)."""

    @property
    def worker_id(self) -> str:
        return self.need.name

    @property
    def role(self) -> str:
        return self.need.role

    @property
    def pending(self) -> bool:
        return not self.done and (self.restart_at is not None
                                  or (self.actor is not None and self.placed is None))


class Unplaced(RuntimeError):
    """Some actor was not placed within the bound (the message is the one-line report)."""


def _last_said(exc: BaseException) -> str:
    """The last non-empty line of an exception's text (a Ray error carries a whole remote
    traceback; its last line says why)."""
    said = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return said[-1].rstrip(".") if said else type(exc).__name__


def _node_name(node_id: str, nodes: list[dict[str, Any]]) -> str:
    for n in nodes:
        if n["NodeID"] == node_id:
            return f"{node_id[:8]} ({n.get('NodeManagerAddress')}:{n.get('NodeManagerPort')})"
    return node_id[:8]


def cluster_line(nodes: list[dict[str, Any]]) -> str:
    """``Ray cluster: 2 live nodes: 777c0f33 (127.0.0.1:33917) 2 CPU; ...``."""
    live = live_nodes(nodes)
    parts = [f"{_node_name(n['NodeID'], nodes)} {fmt_resources(schedulable(n))}" for n in live]
    return f"Ray cluster: {len(live)} live node{'s' if len(live) != 1 else ''}: " + "; ".join(parts)


class _RayRun:
    """One run on the cluster: the slots, their actors, the loop and the stop."""

    def __init__(self, ray: Any, config: TrainConfig, options: RayOptions, run_dir: Path,
                 echo: Callable[[str], None]) -> None:
        self.ray = ray
        self.config = config
        self.options = options
        self.run_dir = run_dir
        self.echo = echo
        self.label = options.demonstrator_resource
        self.needs = run_needs(config.workers, config.demonstrators, options.server_cpus,
                               options.worker_cpus, self.label)
        self.slots = [_Slot(need) for need in self.needs[1:]]
        self.gate_open = False
        """Every actor placed once, or the bound passed with ``allow_partial``: from then on
        an unplaced actor is reported and the run goes on."""
        self.server: Any = None
        self.server_placed: dict[str, Any] | None = None
        self.serving: Any = None
        """The server actor's ``serving`` call: it resolves when the server stops serving,
        and raises when its actor died."""
        self.readings = ServerReadings()
        self.endpoint = ""
        self.stats_endpoint: str | None = None
        self.bound: tuple[str, str | None] = ("", None)
        """The addresses the server bound (a wildcard port made concrete): a restart binds
        them again, so the workers' endpoint stays right."""
        self.here = ray.get_runtime_context().get_node_id()
        self.worker_cls = ray.remote(WorkerActor)
        self.client_keys = None
        if config.keys is not None:
            from transport.security import load_client_keys
            self.client_keys = load_client_keys(config.keys, config.key_name)

    # --- placement -------------------------------------------------------------------
    def _unplaceable(self, msg: str) -> None:
        """Refuse a role no live node can take, or say it waits (--allow-partial)."""
        if not self.options.allow_partial:
            raise Unplaced(f"{msg} (--allow-partial would go on without them)")
        self.echo(f"placement: {msg}; going on without them until such a node joins "
                  f"(--allow-partial)")

    def check_cluster(self) -> None:
        """Say what the cluster is; refuse at once what could never be placed."""
        nodes = self.ray.nodes()
        self.echo(cluster_line(nodes))
        if self.label and self.config.demonstrators and not any(
                has_label(n, self.label) for n in live_nodes(nodes)):
            self._unplaceable(f"no live node of the Ray cluster has the resource "
                              f"{self.label!r}: the demonstrators cannot be placed")
        if self.label and self.config.workers and not any(
                not has_label(n, self.label) for n in live_nodes(nodes)):
            self._unplaceable(f"every live node has the resource {self.label!r}: the A3C "
                              f"workers go only on nodes without it")
        early = early_shortfall(self.needs, nodes)
        if early:
            self.echo(f"placement: {early}; waiting up to {self.options.placement_timeout_s:.0f}"
                      f" s for nodes to join (--placement-timeout)")

    def report(self, pending: list[ActorNeed], waited_s: float) -> str:
        return unplaced_report(pending, self.needs, self.ray.nodes(), waited_s, self.label,
                               self.ray.available_resources())

    def start_server(self, interrupted: Callable[[], bool], config: TrainConfig | None = None,
                     uptime_at: tuple[float, float] | None = None) -> dict[str, Any]:
        """Place the server actor on this node, start it (bounded waits); what it said."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        self.server = self.ray.remote(ServerActor).options(
            num_cpus=self.options.server_cpus, max_concurrency=2,  # serving, and stop
            scheduling_strategy=NodeAffinitySchedulingStrategy(node_id=self.here, soft=False),
        ).remote(config or self.config, str(self.run_dir))
        placing = self.server.placement.remote()
        t0 = time.monotonic()
        while not self.ray.wait([placing], timeout=_POLL_S)[0]:
            if interrupted():
                raise KeyboardInterrupt
            if time.monotonic() - t0 >= self.options.placement_timeout_s:
                raise Unplaced(f"{self.report([self.needs[0]], time.monotonic() - t0)}; "
                               f"the run needs its server")
        try:
            self.server_placed = self.ray.get(placing)
        except self.ray.exceptions.RayError as exc:  # Ray gave up on it (unschedulable)
            raise Unplaced(f"{self.report([self.needs[0]], time.monotonic() - t0)}; Ray: "
                           f"{_last_said(exc)}") from None
        try:
            info = self.ray.get(self.server.start.remote(uptime_at),
                                timeout=SERVER_START_TIMEOUT_S)
        except self.ray.exceptions.GetTimeoutError:
            raise RuntimeError(f"the server actor did not start within "
                               f"{SERVER_START_TIMEOUT_S:.0f} s") from None
        except self.ray.exceptions.RayError as exc:
            raise RuntimeError(f"the server actor failed to start: {_last_said(exc)}") from None
        self.endpoint, self.stats_endpoint = info["endpoint"], info["stats_endpoint"]
        self.bound = (info["bound"], info["stats_bound"])
        self.serving = self.server.serving.remote()
        return info

    def server_gone(self) -> str | None:
        """Why the server actor is no longer serving (its death, or its serving loop
        ended), or None while it serves."""
        if self.serving is None or not self.ray.wait([self.serving], timeout=0)[0]:
            return None
        try:
            self.ray.get(self.serving)
            return "stopped serving"
        except self.ray.exceptions.RayError as exc:
            return f"died ({type(exc).__name__})"

    def _end_server_actor(self) -> None:
        """Kill the old server actor and wait (bounded) until Ray says it is gone: one that
        stopped serving, or whose start timed out, may still hold the ports the new one binds."""
        if self.server is None:
            return
        try:
            self.ray.kill(self.server)
        except Exception:  # already gone
            return
        end = time.monotonic() + SERVER_GONE_TIMEOUT_S
        while time.monotonic() < end:
            try:
                self.ray.get(self.server.placement.remote(), timeout=1.0)
            except self.ray.exceptions.GetTimeoutError:
                continue
            except self.ray.exceptions.RayError:
                return  # dead
            time.sleep(_POLL_S)  # answered: not dead yet

    def restart_server(self, how: str, interrupted: Callable[[], bool]) -> None:
        """Bring the server back as the local supervisor does (module doc), or raise when
        it used its restarts."""
        cfg = self.config
        self.serving = None
        self._end_server_actor()
        delay, line = self.readings.next_restart(how, cfg.max_restarts,
                                                 f"see {self.run_dir / 'logs'}")
        self.echo(line)
        time.sleep(delay)
        again = restart_config(cfg, self.run_dir, *self.bound)
        try:
            info = self.start_server(interrupted, again, uptime_at=self.readings.uptime_at)
        except RuntimeError as exc:  # Unplaced too
            self.echo(f"the restarted parameter server failed: {exc}")
            return  # still gone: the loop's next turn restarts it again, after more backoff
        self.echo(self.readings.back(info))

    def claimed_cpus(self) -> dict[str, float]:
        """CPUs this run has put (or pinned) on each node: the server and the A3C workers."""
        claimed = {self.here: self.options.server_cpus}
        for s in self.slots:
            node = s.placed["node"] if s.placed else s.pinned_node
            if node is not None and s.actor is not None and not s.done:
                claimed[node] = claimed.get(node, 0.0) + s.need.resources.get("CPU", 0.0)
        return claimed

    def start(self, slot: _Slot) -> None:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        options: dict[str, Any] = {"num_cpus": slot.need.resources.get("CPU", 0.0),
                                   "max_concurrency": 2,
                                   "resources": {k: v for k, v in slot.need.resources.items()
                                                 if k != "CPU"}}
        slot.pinned_node = None
        slot.actor = slot.placed = slot.ref = slot.placing = None
        if slot.role == "a3c" and self.label:
            node = choose_a3c_node(self.ray.nodes(), self.label, self.claimed_cpus())
            if node is None:  # every node without the label is gone: try again later
                slot.restart_at = time.monotonic() + RESTART_MAX_S
                if not slot.reported:
                    self.echo(f"{slot.worker_id}: no live node without {self.label!r} to "
                              f"place it on; trying again every {RESTART_MAX_S:.0f} s")
                    slot.reported = True
                return
            slot.pinned_node = node
            options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(node_id=node,
                                                                            soft=False)
        seed = worker_sequence(self.config.seed, TRAIN_ORIGIN, slot.worker_id, slot.restarts)
        slot.actor = self.worker_cls.options(**options).remote(
            self.config, slot.role, slot.worker_id, self.endpoint, seed,
            str(self.run_dir / "logs" / f"{slot.worker_id}.log"))
        slot.placing = slot.actor.placement.remote()
        slot.ref = slot.actor.run.remote()
        slot.created_at = time.monotonic()
        slot.restart_at = None
        slot.reported = False

    def poll_placements(self) -> None:
        placing = {s.placing: s for s in self.slots if s.placing is not None}
        if not placing:
            return
        ready, _ = self.ray.wait(list(placing), num_returns=len(placing), timeout=0)
        nodes = self.ray.nodes() if ready else []
        for ref in ready:
            slot = placing[ref]
            slot.placing = None
            try:
                slot.placed = self.ray.get(ref)
            except Exception:  # the actor died before it answered: its run call says how
                continue
            p = slot.placed
            slot.refused, slot.placed_once = False, True
            self.echo(f"placed {slot.worker_id} ({slot.role}) on node "
                      f"{_node_name(p['node'], nodes)} pid {p['pid']} "
                      f"({fmt_resources(p['resources'])}) after "
                      f"{time.monotonic() - slot.created_at:.1f} s")

    def unplaced(self, older_than_s: float) -> list[_Slot]:
        now = time.monotonic()
        return [s for s in self.slots if s.actor is not None and s.placed is None
                and not s.done and now - s.created_at >= older_than_s]

    def report_late_restarts(self) -> None:
        """A restarted actor Ray has not placed within the bound: said once; the run goes on."""
        late = [s for s in self.unplaced(self.options.placement_timeout_s) if not s.reported]
        if late:
            waited = time.monotonic() - min(s.created_at for s in late)
            self.echo(f"placement: {self.report([s.need for s in late], waited)}; the run goes "
                      f"on without {'them' if len(late) > 1 else 'it'} until placed")
            for s in late:
                s.reported = True

    # --- deaths and restarts ---------------------------------------------------------
    def poll_runs(self) -> None:
        live = {s.ref: s for s in self.slots if s.ref is not None}
        if not live:  # every slot waits for a restart: this is the loop's pause then
            time.sleep(_POLL_S)
            return
        ready, _ = self.ray.wait(list(live), num_returns=len(live), timeout=_POLL_S)
        for ref in ready:
            slot = live[ref]
            slot.ref = None
            try:
                self.ray.get(ref)
                slot.done = True  # returned: it was told to stop, or gave up
            except self.ray.exceptions.ActorUnschedulableError as exc:
                self.unschedulable(slot, exc)
            except (self.ray.exceptions.RayActorError, self.ray.exceptions.RayTaskError) as exc:
                self.died(slot, exc)

    def unschedulable(self, slot: _Slot, exc: BaseException) -> None:
        """Ray refused the actor outright (a hard node affinity it cannot meet): unplaced, not
        dead, so no restart is used; tried again later once the run is going."""
        line = (f"{self.report([slot.need], time.monotonic() - slot.created_at)}; Ray: "
                f"{_last_said(exc)}")
        if not self.gate_open and not self.options.allow_partial:
            raise Unplaced(f"{line}; stopped (--allow-partial would go on without it)")
        slot.placing = None
        slot.restart_at = time.monotonic() + RESTART_MAX_S
        if not slot.refused:
            self.echo(f"placement: {line}; trying again every {RESTART_MAX_S:.0f} s")
            slot.refused = slot.reported = True

    def died(self, slot: _Slot, exc: BaseException) -> None:
        why = type(exc).__name__
        if slot.placed is not None:
            nodes = self.ray.nodes()
            gone = not any(n["NodeID"] == slot.placed["node"] for n in live_nodes(nodes))
            if gone:
                why += f": its node {_node_name(slot.placed['node'], nodes)} is gone"
        slot.placing = None
        if slot.restarts >= self.config.max_restarts:
            slot.done = slot.lost = True
            self.echo(f"{slot.worker_id} died ({why}) and has used its "
                      f"{self.config.max_restarts} restarts; lost, running without it")
            return
        delay = restart_delay(slot.restarts)  # the local supervisor's jittered backoff
        slot.restarts += 1
        slot.restart_at = time.monotonic() + delay
        self.echo(f"{slot.worker_id} died ({why}); restart {slot.restarts}/"
                  f"{self.config.max_restarts} in {delay:.1f} s")

    def restart_due(self) -> None:
        for slot in self.slots:
            if slot.restart_at is not None and time.monotonic() >= slot.restart_at:
                self.start(slot)

    # --- progress ----------------------------------------------------------------------
    def actors(self) -> dict[str, list[str]]:
        """The worker actors by state: live (placed and running), pending, lost."""
        return {"live": [s.worker_id for s in self.slots
                         if s.placed is not None and s.ref is not None and not s.done],
                "pending": [s.worker_id for s in self.slots if s.pending],
                "lost": [s.worker_id for s in self.slots if s.lost]}

    def snapshot(self) -> dict[str, Any] | None:
        from parameter_server.client import ServerTimeout, read_stats
        try:
            snap = read_stats(self.stats_endpoint, timeout_s=min(5.0, self.config.timeout_s),
                              keys=self.client_keys) if self.stats_endpoint else None
        except ServerTimeout:
            return None
        if snap is not None:
            self.readings.read(snap)
        return snap

    def placements(self) -> dict[str, Any]:
        out = {s.worker_id: s.placed for s in self.slots if s.placed is not None}
        if self.server_placed is not None:
            out["server"] = self.server_placed
        return out

    # --- stop --------------------------------------------------------------------------
    def stop_all(self) -> dict[str, Any] | None:
        """Pending actors killed at once, running ones told to stop and given `STOP_GRACE_S`,
        then killed; the server's final checkpoint and stats (``None`` without a server)."""
        ray = self.ray
        running = []
        for slot in self.slots:
            if slot.actor is None:
                continue
            if slot.placed is not None and slot.ref is not None:
                slot.actor.stop.remote()
                running.append(slot.ref)
            else:
                ray.kill(slot.actor)
        if running:
            ray.wait(running, num_returns=len(running), timeout=STOP_GRACE_S)
        for slot in self.slots:
            if slot.actor is not None:
                ray.kill(slot.actor)
        final = None
        if self.server is not None:
            if self.endpoint:
                try:
                    final = ray.get(self.server.stop.remote(), timeout=SERVER_STOP_TIMEOUT_S)
                except Exception as exc:
                    self.echo(f"the server actor did not stop cleanly: {exc}")
            ray.kill(self.server)
        return final


def train_on_ray(config: TrainConfig, options: RayOptions = RayOptions(),
                 echo: Callable[[str], None] = print,
                 should_stop: Callable[[], bool] = lambda: False) -> TrainSummary:
    """Run ``config`` on the Ray cluster of ``options`` (see the module doc) until its
    duration or budget, SIGTERM, Ctrl-C or ``should_stop()``; returns what a local
    `workers.launch.supervisor.train` returns, with each placed actor's pid, node and Ray
    resources in the final stats under ``"ray"``. Raises `Unplaced` (after a prompt stop)
    when an actor is not placed within the bound and partial runs are not allowed."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("the Ray launcher needs Ray: pip install 'pi-a3c[ray]'") from None
    if config.eval_every_s > 0:
        raise ValueError("--eval-every is not available with --launcher ray (yet): evaluate "
                         "checkpoints with pi-a3c eval")
    if config.workers + config.demonstrators < 1:
        raise ValueError("a run needs at least one worker")
    # The server actor's working directory is not the driver's: its paths go absolute.
    config = with_start_paths(config)
    run_dir = Path(config.run_dir or f"runs/train-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    started_ray = not ray.is_initialized()
    if started_ray:
        if options.address:
            check_reachable(options.address)
        try:
            ray.init(address=options.address, include_dashboard=False, log_to_driver=False)
        except Exception as exc:  # no cluster there, no token, ...: one line, not a traceback
            where = f"the Ray cluster at {options.address}" if options.address else "Ray here"
            raise RuntimeError(f"could not start or reach {where}: {_last_said(exc)}") from None
    stop = {"now": False}
    main = threading_is_main()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True)) if main else None
    reason, final, failure = "duration", None, None
    start_t = time.monotonic()
    stop_t: float | None = None
    run: _RayRun | None = None
    try:
        run = _RayRun(ray, config, options, run_dir, echo)
        run.check_cluster()
        run.start_server(lambda: stop["now"] or should_stop())
        echo(f"server {run.endpoint} (stats {run.stats_endpoint}) as a Ray actor on node "
             f"{_node_name(run.here, ray.nodes())}; {config.workers} a3c + "
             f"{config.demonstrators} demonstrator actors; run dir {run_dir}")
        start_t = time.monotonic()
        for slot in run.slots:
            run.start(slot)
        next_progress = start_t + config.progress_every_s
        next_look = start_t
        interrupted = lambda: stop["now"] or should_stop()  # noqa: E731
        while True:
            now = time.monotonic()
            if stop["now"] or should_stop():
                reason = "signal" if stop["now"] else reason
                break
            if config.duration_s is not None and now - start_t >= config.duration_s:
                break
            gone = run.server_gone()
            if gone is not None or run.serving is None:  # dead, or its restart failed
                run.restart_server(gone or "is still down", interrupted)
                continue
            if now >= next_look:  # the version and training time a death would cost
                next_look = now + 1.0
                run.snapshot()
            run.poll_placements()
            if not run.gate_open:
                late = [s for s in run.slots if not s.placed_once and not s.done]
                if not late:
                    run.gate_open = True
                    echo(f"all {len(run.slots) + 1} actors placed in {now - start_t:.1f} s")
                elif now - start_t >= options.placement_timeout_s:
                    line = run.report([s.need for s in late], now - start_t)
                    if not options.allow_partial:
                        raise Unplaced(f"{line}; stopped (--allow-partial would go on "
                                       f"without them)")
                    echo(f"placement: {line}; going on without them (--allow-partial)")
                    for s in late:
                        s.reported = True
                    run.gate_open = True
            else:
                run.report_late_restarts()
            run.poll_runs()
            run.restart_due()
            if all(s.done for s in run.slots):
                reason = "no-workers"
                echo("every worker has stopped; ending the run")
                break
            if now >= next_progress or config.max_frames is not None:
                snap = run.snapshot()
                if snap is not None and config.max_frames is not None and snap.get(
                        "frames", 0) >= config.max_frames:
                    reason = "max_frames"
                    break
                if snap is not None and now >= next_progress:
                    echo(progress_line(snap, now - start_t, run.actors()))
                    next_progress = now + config.progress_every_s
    except KeyboardInterrupt:
        reason = "interrupted"
        echo("interrupted: stopping workers and server")
    except Unplaced as exc:
        reason, failure = "unplaced", exc
    except RuntimeError as exc:  # the server could not be started, or used its restarts
        reason, failure = "error", exc
    finally:
        stop_t = time.monotonic()
        previous_int = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            if run is not None:
                final = run.stop_all()
                if final is not None:
                    echo(progress_line(final, time.monotonic() - start_t, run.actors()))
                    final["ray"] = {"placements": run.placements(), **run.actors()}
        finally:
            if started_ray:
                ray.shutdown()
            if main:
                signal.signal(signal.SIGINT, previous_int)
                signal.signal(signal.SIGTERM, previous)
    stop_s = time.monotonic() - stop_t
    elapsed = time.monotonic() - start_t
    echo(f"stopped ({reason}) in {stop_s:.1f} s")
    (run_dir / "stopped.json").write_text(json.dumps({
        "reason": reason, "launcher": "ray", "time": time.time(), "stop_s": stop_s,
        "elapsed_s": elapsed,
        "server_restarts": run.readings.restarts if run is not None else 0,
        "updates_lost": run.readings.updates_lost if run is not None else 0,
        "placements": run.placements() if run is not None else {}}) + "\n")
    if failure is not None:
        raise failure
    return TrainSummary(run_dir, run.endpoint if run else "", run.stats_endpoint if run else None,
                        final, {s.worker_id: s.restarts for s in run.slots} if run else {},
                        elapsed, reason, run.readings.restarts if run else 0,
                        run.readings.updates_lost if run else 0)


CONNECT_TIMEOUT_S = 10.0
"""Bound on reaching a cluster's head (``ray.init`` itself retries for minutes)."""


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse, in one line, a ``HOST:PORT`` cluster address where nothing accepts a TCP
    connection within ``timeout_s``; other forms (``auto``, ``ray://...``) are Ray's to
    resolve."""
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "/" in address:
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise RuntimeError(f"nothing answers at the Ray address {address} ({exc.strerror or exc}"
                           f"): is its head started (ray start --head --port {port})?") from None


def threading_is_main() -> bool:
    """Whether this is the main thread (only it may set signal handlers)."""
    import threading

    return threading.current_thread() is threading.main_thread()
