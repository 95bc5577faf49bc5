"""A real Ray cluster for the tests, shut inside namespaces of its own: a PID namespace (so
``ray stop`` there sees only this cluster's processes, and killing the namespace's first
process ends every one of them, whatever state they are in), a network namespace with only
the loopback interface (Ray's servers listen on every interface: here there is only
``lo``) and a mount namespace for that PID namespace's ``/proc``.

Each node is a real raylet started with ``ray start`` (the head with ``--head``, more with
``--address``), all on 127.0.0.1. Commands run inside with ``nsenter``. A node is stopped by
its own raylet's PID, found by the node manager port it was started with. The cluster's token
(Ray's token authentication) is a fresh random one in ``RAY_AUTH_TOKEN``: nothing is written
to ``~/.ray``.

Needs root (``unshare --pid --net``); `unavailable` says why not.
"""
from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
HEAD_PORT = 6379  # the namespace's own port space: no clash with anything outside
OBJECT_STORE_BYTES = 100 * 1024 * 1024  # Ray's floor is 75 MiB; the tests store nothing big
STOP_TIMEOUT_S = 30.0
# The namespace's first process: reaps the orphans Ray's daemons leave (PID 1's job).
_REAPER = ("import os, time\n"
           "while True:\n"
           "    try:\n"
           "        os.wait()\n"
           "    except ChildProcessError:\n"
           "        time.sleep(0.2)\n")


def unavailable() -> str | None:
    """Why the namespaced cluster cannot run here (``None`` when it can)."""
    if os.geteuid() != 0:
        return "PID and network namespaces need root"
    for tool in ("unshare", "nsenter", "ip"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed"
    if not (VENV_BIN / "ray").exists():
        return f"no ray command beside {sys.executable}"
    probe = subprocess.run(["unshare", "--pid", "--fork", "--net", "--mount-proc", "true"],
                           capture_output=True, text=True, timeout=10)
    if probe.returncode != 0:
        return f"unshare --pid --net fails here: {probe.stderr.strip()}"
    return None


def _ns_of(pid: int) -> str | None:
    try:
        return os.readlink(f"/proc/{pid}/ns/pid")
    except OSError:
        return None


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


class RayNamespace:
    """The namespaces and the Ray nodes in them (see the module doc); ``close`` ends all."""

    def __init__(self) -> None:
        self.token = secrets.token_hex(32)
        self.temp_dir = Path(tempfile.mkdtemp(prefix="pa3c-ray-"))  # short: socket paths
        self.unshare = subprocess.Popen(
            ["unshare", "--pid", "--fork", "--net", "--mount-proc", "--", sys.executable,
             "-c", _REAPER], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True)
        self.init_pid = self._first_child(self.unshare.pid, timeout_s=10.0)
        self.pid_ns = _ns_of(self.init_pid)
        self.nodes: dict[int, list[str]] = {}
        self.check(["ip", "link", "set", "lo", "up"])

    @staticmethod
    def _first_child(pid: int, timeout_s: float) -> int:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
            except OSError:
                children = []
            if children:
                return int(children[0])
            time.sleep(0.05)
        raise RuntimeError(f"unshare (pid {pid}) started no process within {timeout_s} s")

    # --- running things inside -----------------------------------------------------
    def env(self, **extra: str) -> dict[str, str]:
        return dict(os.environ, RAY_AUTH_TOKEN=self.token, RAY_USAGE_STATS_ENABLED="0",
                    PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                    **extra)

    def argv(self, argv: Sequence[str]) -> list[str]:
        return ["nsenter", "-t", str(self.init_pid), "-n", "-p", "-m", f"--wd={REPO}", "--",
                *argv]

    def check(self, argv: Sequence[str], timeout_s: float = 120.0) -> str:
        """Run ``argv`` inside and return its output; a failure raises with that output."""
        done = subprocess.run(self.argv(argv), capture_output=True, text=True, cwd=REPO,
                              env=self.env(), timeout=timeout_s)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} failed ({done.returncode}):\n"
                               f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
        return done.stdout + done.stderr

    def popen(self, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen:
        return subprocess.Popen(self.argv(argv), cwd=REPO, env=self.env(), **kwargs)

    # --- nodes ---------------------------------------------------------------------
    @property
    def address(self) -> str:
        return f"127.0.0.1:{HEAD_PORT}"

    def _ray_start(self, extra: Sequence[str], node_manager_port: int) -> None:
        self.check([str(VENV_BIN / "ray"), "start", "--node-ip-address", "127.0.0.1",
                    "--node-manager-port", str(node_manager_port), "--object-store-memory",
                    str(OBJECT_STORE_BYTES), "--disable-usage-stats", *extra])
        self.nodes[node_manager_port] = list(extra)

    def start_head(self, num_cpus: int, node_manager_port: int = 7000) -> None:
        self._ray_start(["--head", "--port", str(HEAD_PORT), "--num-cpus", str(num_cpus),
                         "--include-dashboard", "false", "--temp-dir", str(self.temp_dir)],
                        node_manager_port)

    def add_node(self, num_cpus: int, resources: str, node_manager_port: int) -> None:
        self._ray_start(["--address", self.address, "--num-cpus", str(num_cpus),
                         "--resources", resources], node_manager_port)

    def processes(self) -> list[int]:
        """Every process in the namespace, by its PID out here."""
        if self.pid_ns is None:
            return []
        return [int(p) for p in os.listdir("/proc") if p.isdigit() and _ns_of(int(p)) ==
                self.pid_ns]

    def raylet_pids(self, node_manager_port: int) -> list[int]:
        flag = f"--node_manager_port={node_manager_port}"
        return [pid for pid in self.processes()
                if (cmd := _cmdline(pid)) and cmd[0].endswith("/raylet") and flag in cmd]

    def stop_node(self, node_manager_port: int, timeout_s: float = 20.0) -> list[int]:
        """Stop one node as ``ray stop`` would stop it, by its raylet's PID (SIGTERM; the
        raylet takes its workers with it); returns the PIDs signalled."""
        pids = self.raylet_pids(node_manager_port)
        if not pids:
            raise RuntimeError(f"no raylet with node manager port {node_manager_port}")
        for pid in pids:
            os.kill(pid, signal.SIGTERM)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and self.raylet_pids(node_manager_port):
            time.sleep(0.1)
        for pid in self.raylet_pids(node_manager_port):
            os.kill(pid, signal.SIGKILL)
        return pids

    # --- the end -------------------------------------------------------------------
    def close(self) -> list[int]:
        """A bounded ``ray stop`` inside (it sees only this namespace's processes), then
        SIGKILL to the namespace's first process, which ends every process left in it;
        returns the PIDs ``ray stop`` left (an empty list when it stopped everything)."""
        left: list[int] = []
        try:
            if self.unshare.poll() is None:
                subprocess.run(self.argv([str(VENV_BIN / "ray"), "stop", "--grace-period",
                                          "5"]), capture_output=True, env=self.env(),
                               timeout=STOP_TIMEOUT_S)
                left = [p for p in self.processes() if p != self.init_pid]
        except subprocess.TimeoutExpired:
            left = self.processes()
        finally:
            try:
                os.kill(self.init_pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                self.unshare.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.unshare.kill()
                self.unshare.wait(timeout=10)
            end = time.monotonic() + 10
            while self.processes() and time.monotonic() < end:
                time.sleep(0.1)
            shutil.rmtree(self.temp_dir, ignore_errors=True)
        return left
