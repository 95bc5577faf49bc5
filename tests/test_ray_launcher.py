"""``pi-a3c train --launcher ray`` against real Ray clusters: real raylets started with ``ray
start`` in namespaces of their own (tests/ray_cluster.py: loopback only, and every process
they start ends with them), and the real ``train`` command as a user runs it.

- The README-sized run (server, 2 A3C workers, 1 demonstrator) on a 2-CPU node: every actor
  placed with the default CPU shares, demonstrator updates in the progress lines, a stop
  within a few seconds of the duration, no actor left.
- A run that does not fit: refused after ``--placement-timeout`` with the one line that says
  what is missing, non-zero exit; with ``--allow-partial`` it goes on, counts the pending
  actors and still stops promptly.
- Two nodes (the head and a second raylet with the label resource ``planner``): the
  demonstrator lands on the labelled node and the A3C workers elsewhere (each actor's own
  reported node); stopping the labelled node's raylet, by its PID, kills the demonstrator,
  which is reported lost and pending while the A3C workers train on (the server's stats
  show it); a labelled node that joins again gets it back; SIGTERM ends the run promptly.
- The server actor killed (SIGKILL): restarted on the same addresses from its newest
  checkpoint, said with the updates lost, the workers training on against it.

Slow (Ray, and an actor per process, each importing torch), skipped without Ray (``pip
install 'pi-a3c[ray]'``; CI installs the extra) or without root for the namespaces.
"""
from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")
from tests.ray_cluster import RayNamespace, unavailable  # noqa: E402

_WHY = unavailable()
pytestmark = [pytest.mark.slow] + ([pytest.mark.skip(reason=_WHY)] if _WHY else [])

# A small game of work per update, so that a busy 2-core CI machine sees updates of both roles
# within seconds of the actors' start (the actors' own start, a torch import each, dominates).
TINY = ["--rollouts", "8", "--depth", "4", "--t-max", "10", "--envs-per-worker", "4",
        "--progress-every", "2s", "--checkpoint-every", "600s"]
STOP_BOUND_S = 12.0
"""A stop takes the workers' grace (5 s) and the server's final checkpoint: measured 5.5 s
(docs and deploy/README.md); the bound leaves room for a busy machine."""
START_BOUND_S = 240.0
"""Ray's connection, the server's and every actor's torch import on a busy 2-core machine."""
LABELLED_PORT = 7001
DURATION_WAIT_S = STOP_BOUND_S + 60.0
"""How long past a run's whole duration the test waits for its exit, once a progress line
matched: the stop's bound and a minute of slack for a busy machine (a 2-core CI machine
took 66 s to end a 60 s run that the test had waited on for 60 s, from a line 6 s in).
Promptness itself is checked on ``stopped.json``'s figures, not by this wait."""


@pytest.fixture(scope="module")
def cluster():
    """A one-node Ray cluster of 2 CPUs; closed with a bounded ``ray stop`` and a kill of
    its namespace, and then nothing of it may be left running."""
    ns = RayNamespace()
    try:
        ns.start_head(num_cpus=2)
        yield ns
    finally:
        ns.close()
        left = ns.processes()
        assert not left, f"processes left after the cluster's end: {left}"


_RUNNING: list["Train"] = []


@pytest.fixture(autouse=True)
def no_train_outlives_its_test():
    """A test that failed half-way leaves its ``train`` running: killed here, so that the
    next test has the cluster to itself."""
    yield
    while _RUNNING:
        run = _RUNNING.pop()
        if run.proc.poll() is None:
            try:
                os.kill(run.driver_pid(), signal.SIGKILL)
            except (OSError, ValueError, IndexError):
                pass
            run.proc.kill()
            run.proc.wait(timeout=30)


class Train:
    """A ``pi-a3c train --launcher ray`` run inside the cluster's namespaces, its output read
    line by line as it comes (with the time each line came)."""

    def __init__(self, ns: RayNamespace, run_dir: Path, *args: str) -> None:
        self.run_dir = run_dir
        self.lines: list[str] = []
        self.queue: queue.Queue[str | None] = queue.Queue()
        self.t0 = time.monotonic()
        self.proc = ns.popen([sys.executable, "cli.py", "train", "--launcher", "ray",
                              "--ray-address", ns.address, "--run-dir", str(run_dir), *TINY,
                              *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
        _RUNNING.append(self)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.queue.put(line.rstrip("\n"))
        self.queue.put(None)

    def expect(self, pattern: str, timeout_s: float) -> re.Match:
        """The first line from now on that matches ``pattern`` (bounded wait)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                line = self.queue.get(timeout=min(1.0, max(0.01, end - time.monotonic())))
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(f"train ended ({self.proc.wait()}) before /{pattern}/:\n"
                                     + "\n".join(self.lines))
            self.lines.append(line)
            found = re.search(pattern, line)
            if found:
                return found
        raise AssertionError(f"no line /{pattern}/ within {timeout_s} s:\n"
                             + "\n".join(self.lines))

    def finish(self, timeout_s: float) -> int:
        """The exit code once the command ends (bounded); every line read."""
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError(f"train still running after {timeout_s} s:\n"
                                 + "\n".join(self.lines)) from None
        while (line := self.queue.get(timeout=10)) is not None:
            self.lines.append(line)
        return code

    def driver_pid(self) -> int:
        """The train process itself, by its PID out here (nsenter forks it)."""
        children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text()
        return int(children.split()[0])

    def stopped(self) -> dict:
        return json.loads((self.run_dir / "stopped.json").read_text())

    def figures(self, what: str) -> None:
        """Print the run's measured figures (``pytest -s`` shows them; deploy/README.md)."""
        s = self.stopped()
        placed = [ln for ln in self.lines if ln.startswith(("all 4 actors placed", "placed "))]
        print(f"\n{what}: stop_s {s['stop_s']:.2f}, elapsed_s {s['elapsed_s']:.1f}, command "
              f"{time.monotonic() - self.t0:.1f} s; " + "; ".join(placed))


def demo_updates(line: str) -> int:
    return int(re.search(r"demo updates (\d+)", line).group(1))


def version(line: str) -> int:
    return int(re.search(r"\] v(\d+)", line).group(1))


def no_actors_left(ns: RayNamespace, timeout_s: float = 20.0) -> list[str]:
    """The run's actor processes still alive after ``timeout_s`` (Ray names them
    ``ray::WorkerActor`` and ``ray::ServerActor``)."""
    end = time.monotonic() + timeout_s
    while True:
        left = []
        for pid in ns.processes():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if "WorkerActor" in cmd or "ServerActor" in cmd:
                left.append(f"{pid}: {cmd[:80]}")
        if not left or time.monotonic() > end:
            return left
        time.sleep(0.5)


def test_the_readme_sized_run_is_placed_on_two_cpus_and_stops_promptly(cluster, tmp_path):
    duration = 60.0
    run = Train(cluster, tmp_path / "run", "--workers", "2", "--demonstrators", "1",
                "--duration", f"{duration:g}s")
    run.expect(r"^Ray cluster: 1 live node: \w+ \(127\.0\.0\.1:7000\) 2 CPU$", START_BOUND_S)
    run.expect(r"^all 4 actors placed in", START_BOUND_S)
    line = run.expect(r"demo updates [1-9]\d* .*actors live 3 pending 0 lost 0$", duration)
    assert demo_updates(line.string) > 0
    assert run.finish(DURATION_WAIT_S + duration) == 0, "\n".join(run.lines)
    assert not any("placement:" in ln for ln in run.lines), run.lines
    stopped = run.stopped()
    assert stopped["reason"] == "duration"
    assert stopped["stop_s"] <= STOP_BOUND_S, stopped
    assert stopped["elapsed_s"] - duration <= STOP_BOUND_S + 1.0, stopped
    assert f"stopped (duration) in {stopped['stop_s']:.1f} s" in run.lines
    shares = {name: p["resources"] for name, p in stopped["placements"].items()}
    assert shares == {"server": {"CPU": 0.5}, "a3c-0": {"CPU": 0.5}, "a3c-1": {"CPU": 0.5},
                      "demo-0": {"CPU": 0.5}}
    run.figures(f"README-sized run, {duration:g} s")
    assert not no_actors_left(cluster)


def test_a_run_that_does_not_fit_is_refused_in_one_line_or_goes_on_when_allowed(cluster,
                                                                                 tmp_path):
    # 0.5 + 3 x 1 CPU on 2 CPUs: one A3C worker fits, two actors wait.
    big = ["--workers", "2", "--demonstrators", "1", "--worker-cpus", "1",
           "--placement-timeout", "5s", "--duration", "60s"]
    run = Train(cluster, tmp_path / "refused", *big)
    run.expect(r"^placement: the run needs 3\.5 CPU but the cluster has 2 CPU: short of "
               r"1\.5 CPU; waiting up to 5 s", START_BOUND_S)
    assert run.finish(START_BOUND_S) == 1, "\n".join(run.lines)
    errors = [ln for ln in run.lines if ln.startswith("Error:")]
    assert len(errors) == 1, run.lines
    assert re.fullmatch(r"Error: not placed after 5 s: (a3c-\d|demo-0) \(1 CPU\), (a3c-\d|"
                        r"demo-0) \(1 CPU\); the run needs 3\.5 CPU, the cluster \(1 live "
                        r"node\) has 2 CPU: short of 1\.5 CPU; stopped \(--allow-partial "
                        r"would go on without them\)", errors[0]), errors
    stopped = run.stopped()
    assert stopped["reason"] == "unplaced" and stopped["stop_s"] <= STOP_BOUND_S, stopped
    run.figures("refused")
    assert not no_actors_left(cluster)

    # The server itself cannot be placed: the same one line, whatever Ray made of it.
    run = Train(cluster, tmp_path / "no-server", "--workers", "1", "--demonstrators", "0",
                "--server-cpus", "3", "--placement-timeout", "5s", "--duration", "60s")
    assert run.finish(START_BOUND_S) == 1, "\n".join(run.lines)
    errors = [ln for ln in run.lines if ln.startswith("Error:")]
    assert len(errors) == 1 and errors[0].startswith(
        "Error: not placed after "), run.lines
    assert "server (3 CPU); the run needs 3.5 CPU, the cluster (1 live node) has 2 CPU: " \
           "short of 1.5 CPU" in errors[0], errors
    assert run.stopped()["reason"] == "unplaced"
    assert not no_actors_left(cluster)

    duration = 25.0
    run = Train(cluster, tmp_path / "partial", *big[:-1], f"{duration:g}s", "--allow-partial")
    run.expect(r"^placement: not placed after 5 s: .*short of 1\.5 CPU; going on without "
               r"them \(--allow-partial\)$", START_BOUND_S)
    run.expect(r"actors live 1 pending 2 \(\S+, \S+\) lost 0$", duration)
    assert run.finish(DURATION_WAIT_S + duration) == 0, "\n".join(run.lines)
    stopped = run.stopped()  # the pending actors do not hold the stop up
    assert stopped["reason"] == "duration" and stopped["stop_s"] <= STOP_BOUND_S, stopped
    assert stopped["elapsed_s"] - duration <= STOP_BOUND_S + 1.0, stopped
    run.figures("--allow-partial, 25 s")
    assert not no_actors_left(cluster)


def test_two_nodes_demonstrators_on_the_labelled_one_and_its_loss(cluster, tmp_path):
    cluster.add_node(num_cpus=1, resources='{"planner": 2}', node_manager_port=LABELLED_PORT)
    run = Train(cluster, tmp_path / "run", "--workers", "2", "--demonstrators", "1",
                "--demonstrator-resource", "planner", "--placement-timeout", "10s",
                "--duration", "600s")
    nodes = run.expect(r"^Ray cluster: 2 live nodes: (.*)$", START_BOUND_S).group(1)
    labelled = re.search(rf"(\w+) \(127\.0\.0\.1:{LABELLED_PORT}\) 1 CPU, 2 planner", nodes)
    head = re.search(r"(\w+) \(127\.0\.0\.1:7000\) 2 CPU", nodes)
    assert labelled and head, nodes
    run.expect(r"^all 4 actors placed in", START_BOUND_S)
    before = run.expect(r"demo updates [1-9]\d* .*actors live 3 pending 0 lost 0$", 120)
    # Each actor's node as the actor itself reported it (its Ray runtime context).
    assert placed_lines(run.lines) == {"a3c-0": head.group(1), "a3c-1": head.group(1),
                          "demo-0": labelled.group(1)}, run.lines

    signalled = cluster.stop_node(LABELLED_PORT)
    lost_at = time.monotonic()
    assert signalled
    run.expect(rf"^demo-0 died \(\w+: its node {labelled.group(1)} \(127\.0\.0\.1:"
               rf"{LABELLED_PORT}\) is gone\); restart 1/5 in 0\.[2-5]\d? s$", 60)
    run.expect(r"^placement: not placed after 1\d s: demo-0 \(0\.5 CPU, 0\.001 planner\); the "
               r"run needs 2 CPU, 0\.001 planner, the cluster \(1 live node\) has 2 CPU, 0 "
               r"planner: short of 0\.001 planner; the run goes on without it until placed$",
               60)
    pending = r"actors live 2 pending 1 \(demo-0\) lost 0$"
    first = run.expect(pending, 30).string
    end = time.monotonic() + 60  # A3C trains on: a later line with a newer version
    while version(later := run.expect(pending, 30).string) <= version(first):
        assert time.monotonic() < end, run.lines
    assert demo_updates(later) == demo_updates(first)
    # The server's own stats: the demonstrator silent since its node went, A3C updates on.
    asked = time.monotonic()
    snap = json.loads(cluster.check([sys.executable, "cli.py", "stats", "--connect",
                                     str(run.run_dir), "--json"]))
    demo = snap["workers"]["demo-0"]
    assert demo["last_seen_s"] >= asked - lost_at - 5.0, demo
    assert snap["roles"]["a3c"]["accepted"] > 0
    assert snap["roles"]["demonstrator"]["accepted"] == demo_updates(later)

    # A labelled node joins again: the pending demonstrator is placed there and trains.
    cluster.add_node(num_cpus=1, resources='{"planner": 2}', node_manager_port=LABELLED_PORT)
    back = run.expect(rf"^placed demo-0 \(demonstrator\) on node (\w+) \(127\.0\.0\.1:"
                      rf"{LABELLED_PORT}\)", 120).group(1)
    assert back != labelled.group(1)
    run.expect(rf"demo updates (?!{demo_updates(later)} )\d+ .*actors live 3 pending 0 lost 0$",
               120)

    sent = time.monotonic()
    os.kill(run.driver_pid(), signal.SIGTERM)
    assert run.finish(60) == 0, "\n".join(run.lines)
    took = time.monotonic() - sent
    stopped = run.stopped()
    assert stopped["reason"] == "signal" and stopped["stop_s"] <= STOP_BOUND_S, stopped
    assert took <= STOP_BOUND_S + 5.0, took  # the command's own exit included
    run.figures(f"two nodes, SIGTERM to exit {took:.1f} s")
    print("node loss: " + "; ".join(ln for ln in run.lines if ln.startswith(
        ("demo-0 died", "placement:", "placed demo-0"))))
    assert not no_actors_left(cluster)


def test_a_killed_server_actor_is_restarted_from_its_newest_checkpoint(cluster, tmp_path):
    # As the local supervisor does: the same node and addresses, the newest checkpoint, the
    # training time read last; the workers reconnect by themselves and train on.
    run = Train(cluster, tmp_path / "run", "--workers", "1", "--demonstrators", "1",
                "--checkpoint-every", "3s", "--duration", "600s")
    run.expect(r"^all 3 actors placed in", START_BOUND_S)
    run.expect(r"demo updates [1-9]\d* .*actors live 2 pending 0 lost 0$", 120)
    end = time.monotonic() + 60
    while not list((run.run_dir / "checkpoints").glob("ckpt-*.pt")):
        assert time.monotonic() < end, "no checkpoint"
        time.sleep(0.2)

    def stats() -> dict:
        return json.loads(cluster.check([sys.executable, "cli.py", "stats", "--connect",
                                         str(run.run_dir), "--json"]))
    def cmdline(pid: int) -> str:
        try:
            return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        except OSError:  # it exited since the listing
            return ""
    before, read_before = stats(), time.monotonic()  # the snapshot was taken before this
    servers = [pid for pid in cluster.processes() if "ServerActor" in cmdline(pid)]
    assert len(servers) == 1, servers
    os.kill(servers[0], signal.SIGKILL)
    run.expect(r"^the parameter server died \(\w+\); restart 1/5 from its newest checkpoint "
               r"in 0\.\d s$", 60)
    back = run.expect(r"^the parameter server is back at version (\d+) \(epoch (\d+)\): at "
                      r"least (\d+) updates lost \(version (\d+) was the last seen\)", 120)
    resumed, epoch, lost = int(back.group(1)), int(back.group(2)), int(back.group(3))
    assert lost == max(0, int(back.group(4)) - resumed)  # a checkpoint after the last look: 0
    end = time.monotonic() + 120  # training again, on the new server
    while version(run.expect(r"actors live 2 pending 0 lost 0$", 60).string) <= resumed:
        assert time.monotonic() < end, run.lines
    read_after, after = time.monotonic(), stats()  # and this one after this
    assert after["epoch"] == epoch != before["epoch"]  # a new server process
    # Its clock went on from the launcher's last reading: the time between the two reads is
    # all there (the checkpoint's, or the last metrics row's, would miss the restart's wait
    # and the new actor's start, seconds on this machine).
    went = after["total_uptime_s"] - before["total_uptime_s"]
    assert went >= (read_after - read_before) - 1.0, (went, read_after - read_before)
    assert after["roles"]["a3c"]["accepted"] > 0 and after["updates"] > 0

    os.kill(run.driver_pid(), signal.SIGTERM)
    assert run.finish(60) == 0, "\n".join(run.lines)
    stopped = run.stopped()
    assert stopped["reason"] == "signal" and stopped["server_restarts"] == 1, stopped
    assert stopped["updates_lost"] == lost
    print("server kill: " + "; ".join(ln for ln in run.lines if ln.startswith(
        "the parameter server")))
    assert not no_actors_left(cluster)


def placed_lines(lines: list[str]) -> dict[str, str]:
    """Each worker actor's node (the first time it was placed), from the ``placed`` lines."""
    out: dict[str, str] = {}
    for line in lines:
        m = re.match(r"^placed (\S+) \(\w+\) on node (\w+) ", line)
        if m and m.group(1) not in out:
            out[m.group(1)] = m.group(2)
    return out
