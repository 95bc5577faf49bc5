"""``pi-a3c train --launcher ray``: the processes of a `workers.launch.supervisor` run, placed as Ray
actors on a Ray cluster, with ZeroMQ still the data path.

Ray only places and restarts processes here: the parameter server actor binds its ZeroMQ
sockets as a local run's server does, each worker actor runs the same `Worker` loop against
that endpoint, and the driver (the ``train`` command) reads the same stats socket for its
progress lines. So the protocol, the run directory, checkpoints, metrics and ``pi-a3c
stats`` are those of a local run. (Ray pickles the actors' constructor arguments on its own
control plane; nothing on this project's wire is pickled.)

- The server actor takes one CPU on the driver's node (``NodeAffinitySchedulingStrategy``), so
  its run directory is the driver's. When it binds a wildcard address (``tcp://0.0.0.0:*``, for
  workers on other nodes) its endpoint is advertised with that node's IP address.
- Each A3C worker and demonstrator is an actor of one CPU; demonstrators also take a sliver
  of the custom resource ``demonstrator_resource`` when one is named, so Ray puts them only on
  nodes started with it (``ray start --resources '{"planner": 8}'``).
- A worker actor that dies (its process killed, its node lost) is started again after the
  supervisor's growing delay, up to ``max_restarts``; its run method returning ends the slot.
- The run stops at ``duration_s``, at ``max_frames``, on Ctrl-C or SIGTERM: the workers are
  told to stop, then the server writes its final checkpoint.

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

from ..config import TrainConfig
from ..seeding import TRAIN_ORIGIN, worker_sequence
from .supervisor import TrainSummary, progress_line

RESTART_BASE_S = 0.5
RESTART_MAX_S = 10.0
# A demonstrator's claim on the label resource: tiny, so any number fit on a labelled node
# (its one CPU is what limits how many run there).
_LABEL_SHARE = 0.001


class ServerActor:
    """The parameter server in a Ray actor: bound in the constructor, served by a thread."""

    def __init__(self, config: TrainConfig, run_dir: str) -> None:
        import logging
        import threading

        import torch

        from .supervisor import make_server

        torch.set_num_threads(1)
        logging.basicConfig(level=logging.INFO)
        Path(run_dir, "logs").mkdir(parents=True, exist_ok=True)
        self.server = make_server(config, run_dir)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True,
                                       name="parameter-server")
        self.thread.start()

    def endpoints(self) -> tuple[str, str | None]:
        """The endpoints as other nodes reach them (a wildcard host becomes this node's IP)."""
        import ray

        here = ray.util.get_node_ip_address()

        def public(endpoint: str | None) -> str | None:
            if endpoint is None:
                return None
            for wildcard in ("tcp://0.0.0.0:", "tcp://*:", "tcp://[::]:"):
                if endpoint.startswith(wildcard):
                    return f"tcp://{here}:{endpoint[len(wildcard):]}"
            return endpoint
        return public(self.server.endpoint), public(self.server.stats_endpoint)

    def stop(self) -> dict[str, Any]:
        """Stop serving, write the final checkpoint and metrics; returns the final stats."""
        self.server.stop()
        self.thread.join(timeout=30)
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
        import ray

        ctx = ray.get_runtime_context()
        return {"pid": os.getpid(), "node": ctx.get_node_id(),
                "resources": ctx.get_assigned_resources()}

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
    role: str
    worker_id: str
    actor: Any = None
    ref: Any = None
    restarts: int = 0
    restart_at: float | None = None
    done: bool = False


def train_on_ray(config: TrainConfig, address: str | None = None,
                 demonstrator_resource: str | None = None,
                 echo: Callable[[str], None] = print,
                 should_stop: Callable[[], bool] = lambda: False) -> TrainSummary:
    """Run ``config`` on the Ray cluster at ``address`` (see the module doc) until its
    duration or budget, SIGTERM, Ctrl-C or ``should_stop()``; returns what a local
    `workers.launch.supervisor.train` returns, with each running worker's pid, node and Ray
    resources in the final stats under ``"ray"``."""
    import threading

    try:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    except ImportError:
        raise RuntimeError("the Ray launcher needs Ray: pip install 'pi-a3c[ray]'") from None
    if config.eval_every_s > 0:
        raise ValueError("--eval-every is not available with --launcher ray (yet): evaluate "
                         "checkpoints with pi-a3c eval")
    if config.workers + config.demonstrators < 1:
        raise ValueError("a run needs at least one worker")
    run_dir = Path(config.run_dir or f"runs/train-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    started_ray = not ray.is_initialized()
    if started_ray:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    if demonstrator_resource and config.demonstrators and not any(
            demonstrator_resource in node.get("Resources", {}) for node in ray.nodes()
            if node.get("Alive")):
        raise RuntimeError(f"no node of the Ray cluster has the resource "
                           f"{demonstrator_resource!r}: the demonstrators could never start")
    client_keys = None
    if config.keys is not None:
        from transport.security import load_client_keys
        client_keys = load_client_keys(config.keys, config.key_name)
    here = ray.get_runtime_context().get_node_id()
    server = ray.remote(num_cpus=1)(ServerActor).options(
        scheduling_strategy=NodeAffinitySchedulingStrategy(node_id=here, soft=False),
        name=None).remote(config, str(run_dir))
    endpoint, stats_endpoint = ray.get(server.endpoints.remote(), timeout=300)
    echo(f"server {endpoint} (stats {stats_endpoint}) as a Ray actor; {config.workers} a3c + "
         f"{config.demonstrators} demonstrator actors; run dir {run_dir}")
    worker_cls = ray.remote(WorkerActor)
    slots = ([_Slot("a3c", f"a3c-{i}") for i in range(config.workers)]
             + [_Slot("demonstrator", f"demo-{i}") for i in range(config.demonstrators)])

    def start(slot: _Slot) -> None:
        options: dict[str, Any] = {"num_cpus": 1, "max_concurrency": 2}
        if slot.role == "demonstrator" and demonstrator_resource:
            options["resources"] = {demonstrator_resource: _LABEL_SHARE}
        seed = worker_sequence(config.seed, TRAIN_ORIGIN, slot.worker_id, slot.restarts)
        slot.actor = worker_cls.options(**options).remote(
            config, slot.role, slot.worker_id, endpoint, seed,
            str(run_dir / "logs" / f"{slot.worker_id}.log"))
        slot.ref = slot.actor.run.remote()
        slot.restart_at = None

    def snapshot() -> dict[str, Any] | None:
        from parameter_server.client import ServerTimeout, read_stats
        try:
            return read_stats(stats_endpoint, timeout_s=min(5.0, config.timeout_s),
                              keys=client_keys) if stats_endpoint else None
        except ServerTimeout:
            return None

    stop = {"now": False}
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True)) if main else None
    start_t = time.monotonic()
    reason, final = "duration", None
    try:
        for slot in slots:
            start(slot)
        next_progress = start_t + config.progress_every_s
        while not stop["now"] and not should_stop():
            now = time.monotonic()
            if config.duration_s is not None and now - start_t >= config.duration_s:
                break
            live = {s.ref: s for s in slots if s.ref is not None}
            ready, _ = ray.wait(list(live), num_returns=len(live), timeout=0.2) if live \
                else ([], [])
            for ref in ready:
                slot = live[ref]
                slot.ref = None
                try:
                    ray.get(ref)
                    slot.done = True  # returned: it was told to stop, or gave up
                except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError) as exc:
                    if slot.restarts >= config.max_restarts:
                        slot.done = True
                        echo(f"{slot.worker_id} died ({type(exc).__name__}) and has used its "
                             f"{config.max_restarts} restarts; running without it")
                        continue
                    delay = min(RESTART_MAX_S, RESTART_BASE_S * 2 ** slot.restarts)
                    slot.restarts += 1
                    slot.restart_at = time.monotonic() + delay
                    echo(f"{slot.worker_id} died ({type(exc).__name__}); restart "
                         f"{slot.restarts}/{config.max_restarts} in {delay:.1f} s")
            for slot in slots:
                if slot.restart_at is not None and time.monotonic() >= slot.restart_at:
                    start(slot)
            if all(s.done for s in slots):
                reason = "no-workers"
                echo("every worker has stopped; ending the run")
                break
            if now >= next_progress or config.max_frames is not None:
                snap = snapshot()
                if snap is not None and config.max_frames is not None and snap.get(
                        "frames", 0) >= config.max_frames:
                    reason = "max_frames"
                    break
                if snap is not None and now >= next_progress:
                    echo(progress_line(snap, now - start_t))
                    next_progress = now + config.progress_every_s
        else:
            reason = "signal"
    except KeyboardInterrupt:
        reason = "interrupted"
        echo("interrupted: stopping workers and server")
    finally:
        previous_int = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            placements = {}
            for slot in slots:
                if slot.actor is not None and slot.ref is not None:
                    try:
                        placements[slot.worker_id] = ray.get(slot.actor.placement.remote(),
                                                             timeout=10)
                        slot.actor.stop.remote()
                    except Exception:  # an actor that died meanwhile has nothing to stop
                        pass
            pending = [s.ref for s in slots if s.ref is not None]
            if pending:
                ray.wait(pending, num_returns=len(pending), timeout=60)
            for slot in slots:
                if slot.actor is not None:
                    ray.kill(slot.actor)
            try:
                final = ray.get(server.stop.remote(), timeout=120)
            except Exception as exc:
                echo(f"the server actor did not stop cleanly: {exc}")
            ray.kill(server)
            if final is not None:
                echo(progress_line(final, time.monotonic() - start_t))
                final["ray"] = {"placements": placements}
        finally:
            if main:
                signal.signal(signal.SIGINT, previous_int)
                signal.signal(signal.SIGTERM, previous)
            if started_ray:
                ray.shutdown()
    (run_dir / "stopped.json").write_text(json.dumps({"reason": reason, "launcher": "ray",
                                                      "time": time.time()}) + "\n")
    return TrainSummary(run_dir, endpoint, stats_endpoint, final,
                        {s.worker_id: s.restarts for s in slots},
                        time.monotonic() - start_t, reason)
