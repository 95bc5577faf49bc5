"""A network partition between real processes in network namespaces (root only).

The server runs in one namespace, a demonstrator and an A3C worker in two others, each joined
to the server's namespace by its own veth pair (a private /24 per link, nothing routed beyond
them). The demonstrator's link is taken down for 10 s and brought up again: the A3C worker
trains on throughout, the server shows the demonstrator gone (by its silence, ``--alive-after
3``) and back, and the demonstrator reconnects by itself and its gradients are applied again.
The same with CURVE keys on every socket, and a client in a third namespace whose key is not
in the allow-list: it is refused (it says so) and counted in the server's stats.

Skipped, with the reason, when not root or when ``ip netns`` does not work here. Slow.
"""
from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from pathlib import Path

import pytest

from transport import security as S
from tests.test_server_processes import REPO, env

pytestmark = pytest.mark.slow
DOWN_S = 10.0


def _netns_unavailable() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    name = f"pa3c-probe-{uuid.uuid4().hex[:6]}"
    probe = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"ip netns add failed here: {probe.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


_WHY = _netns_unavailable()
if _WHY is not None:
    pytestmark = [pytest.mark.slow, pytest.mark.skip(reason=_WHY)]


def ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if done.returncode != 0:
        raise AssertionError(f"ip {' '.join(args)}: {done.stderr.strip()}")


class Net:
    """Namespaces named ``pa3c-<tag>-<role>``, a veth pair from the server's to each other
    one (10.231.<k>.1 on the server's side, 10.231.<k>.2 on the other), removed on close."""

    def __init__(self, peers: list[str]) -> None:
        tag = uuid.uuid4().hex[:6]
        self.ns = {name: f"pa3c-{tag}-{name}" for name in ["srv", *peers]}
        self.links: dict[str, str] = {}
        self.addr: dict[str, str] = {}
        try:
            for ns in self.ns.values():
                ip("netns", "add", ns)
                ip("-n", ns, "link", "set", "lo", "up")
            for k, peer in enumerate(peers, start=1):
                here, there = f"vs{k}{tag}", f"vp{k}{tag}"
                ip("link", "add", here, "netns", self.ns["srv"], "type", "veth", "peer",
                   "name", there, "netns", self.ns[peer])
                ip("-n", self.ns["srv"], "addr", "add", f"10.231.{k}.1/24", "dev", here)
                ip("-n", self.ns[peer], "addr", "add", f"10.231.{k}.2/24", "dev", there)
                ip("-n", self.ns["srv"], "link", "set", here, "up")
                ip("-n", self.ns[peer], "link", "set", there, "up")
                self.links[peer] = there
                self.addr[peer] = f"10.231.{k}.1"  # the server as this peer reaches it
        except BaseException:
            self.close()
            raise

    def run(self, where: str, args: list[str], **kwargs) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.ns[where], *args], cwd=REPO,
                                env=env(), text=True, **kwargs)

    def link(self, peer: str, up: bool) -> None:
        ip("-n", self.ns[peer], "link", "set", self.links[peer], "up" if up else "down")

    def close(self) -> None:
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


OBSERVER = textwrap.dedent("""
    # Prints the server's stats as one JSON line every 0.5 s: argv endpoint [keys-dir name]
    import json, sys, time
    from parameter_server.client import ServerTimeout, StatsClient
    keys = None
    if len(sys.argv) > 2:
        from transport.security import load_client_keys
        keys = load_client_keys(sys.argv[2], sys.argv[3])
    with StatsClient(sys.argv[1], timeout_s=2.0, keys=keys) as st:
        while True:
            try:
                s = st.snapshot()
            except ServerTimeout as e:
                print(json.dumps({"error": str(e)}), flush=True)
                continue
            print(json.dumps({"t": time.time(), "version": s["version"],
                              "refused": s["refused"], "auth": s.get("auth"),
                              "workers": {w: {k: r[k] for k in ("alive", "accepted", "role")}
                                          for w, r in s["workers"].items()}}), flush=True)
            time.sleep(0.5)
""")

INTRUDER = textwrap.dedent("""
    # Registers with a key pair the server does not allow: argv endpoint keys-dir server.key
    import sys
    from parameter_server.client import ServerClient, ServerTimeout
    from transport.security import ClientKeys, load_client_keys
    own = load_client_keys(sys.argv[2], "stranger")
    from zmq.auth import load_certificate
    server_public = load_certificate(sys.argv[3])[0]  # the real server's public key
    keys = ClientKeys(server_public, own.public, own.secret, "stranger", own.directory)
    with ServerClient(sys.argv[1], "a3c", "intruder", timeout_s=3.0, keys=keys) as c:
        try:
            c.register()
            print("REGISTERED")
        except ServerTimeout as e:
            print("REFUSED", e)
""")


class Lines:
    """The observer's JSON lines, read in a thread; ``wait(pred)`` returns the first match."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.q: queue.Queue = queue.Queue()
        self.last: dict = {}
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.q.put(json.loads(line))
            except json.JSONDecodeError:
                pass

    def latest(self, timeout_s: float = 5.0) -> dict:
        """The newest line read so far (waits for a fresh one first)."""
        snap = self.wait(lambda s: True, timeout_s, "stats")
        while True:
            try:
                more = self.q.get_nowait()
            except queue.Empty:
                return snap
            if "error" not in more:
                snap = self.last = more

    def wait(self, pred, timeout_s: float, what: str) -> dict:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                snap = self.q.get(timeout=max(0.05, min(1.0, end - time.monotonic())))
            except queue.Empty:
                continue
            if "error" in snap:
                continue
            self.last = snap
            if pred(snap):
                return snap
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last stats "
                             f"{self.last}")


def accepted(snap: dict, wid: str) -> int:
    return snap["workers"].get(wid, {}).get("accepted", 0)


def partition(tmp_path: Path, curve: bool) -> dict:
    peers = ["demo", "a3c"] + (["intruder"] if curve else [])
    net = Net(peers)
    procs: list[subprocess.Popen] = []
    keys: list[str] = []
    observer_keys: list[str] = []
    if curve:
        S.generate_keys(tmp_path / "keys", ("demo", "a3c", "observer"))
        S.generate_keys(tmp_path / "stranger", ("stranger",))
        keys = ["--keys", str(tmp_path / "keys")]
        observer_keys = [str(tmp_path / "keys"), "observer"]
    cli = [sys.executable, str(REPO / "cli.py")]
    worker = [*cli, "worker", "--t-max", "10", "--timeout", "2", "--rollouts", "8", "--depth",
              "4"]
    try:
        procs.append(net.run("srv", [*cli, "server", "--bind", "tcp://0.0.0.0:5555",
                                     "--stats-bind", "tcp://127.0.0.1:5556", "--run-dir",
                                     str(tmp_path / "run"), "--alive-after", "3", "--quiet",
                                     "--checkpoint-every", "0",
                                     *(keys or ["--insecure"])],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        logs = {}
        for peer, role in (("demo", "demonstrator"), ("a3c", "a3c")):
            logs[peer] = open(tmp_path / f"{peer}.log", "w")
            procs.append(net.run(peer, [*worker, "--server", f"tcp://{net.addr[peer]}:5555",
                                        "--role", role, "--id", peer, *keys,
                                        *(["--key-name", peer] if curve else [])],
                                 stdout=logs[peer], stderr=subprocess.STDOUT))
        script = tmp_path / "observer.py"
        script.write_text(OBSERVER)
        observer = net.run("srv", [sys.executable, str(script), "tcp://127.0.0.1:5556",
                                   *observer_keys], stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL)
        procs.append(observer)
        lines = Lines(observer)
        up = lines.wait(lambda s: accepted(s, "demo") >= 3 and accepted(s, "a3c") >= 3, 180,
                        "both workers' first updates")
        result: dict = {}
        if curve:
            script = tmp_path / "intruder.py"
            script.write_text(INTRUDER)
            intruder = net.run("intruder", [sys.executable, str(script),
                                            f"tcp://{net.addr['intruder']}:5555",
                                            str(tmp_path / "stranger"),
                                            str(tmp_path / "keys" / "server.key")],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            out, _ = intruder.communicate(timeout=60)
            assert "REFUSED" in out and "refused this client's CURVE key" in out, out
            counted = lines.wait(lambda s: s["auth"]["refused"] >= 1, 10,
                                 "the refused key in the stats")
            assert "intruder" not in counted["workers"]
            result["intruder"] = out.strip()
            result["auth"] = counted["auth"]
        # The partition.
        demo_at_cut = accepted(lines.latest(), "demo")
        net.link("demo", up=False)
        cut_at = time.monotonic()
        gone = lines.wait(lambda s: not s["workers"]["demo"]["alive"], DOWN_S,
                          "the server to mark the demonstrator gone")
        result["gone_after_s"] = time.monotonic() - cut_at
        a3c_during = lines.wait(lambda s: accepted(s, "a3c") > accepted(gone, "a3c"), DOWN_S,
                                "A3C updates during the partition")
        time.sleep(max(0.0, DOWN_S - (time.monotonic() - cut_at)))
        before_up = lines.latest()
        # Nothing of the demonstrator's arrived while it was cut off.
        assert accepted(before_up, "demo") == accepted(gone, "demo")
        net.link("demo", up=True)
        healed_at = time.monotonic()
        back = lines.wait(lambda s: s["workers"]["demo"]["alive"]
                          and accepted(s, "demo") > accepted(before_up, "demo"), 90,
                          "the demonstrator's gradients after the link came back")
        result.update(back_after_s=time.monotonic() - healed_at,
                      demo=(demo_at_cut, accepted(gone, "demo"), accepted(before_up, "demo"),
                            accepted(back, "demo")),
                      a3c=(accepted(up, "a3c"), accepted(a3c_during, "a3c"),
                           accepted(back, "a3c")),
                      refused=back["refused"], auth_end=back["auth"])
        assert back["workers"]["a3c"]["alive"]
        demo_log = (tmp_path / "demo.log").read_text() if (tmp_path / "demo.log").exists() \
            else ""
        assert "reconnecting in" in demo_log, demo_log[-2000:]
        return result
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        net.close()


def _report(name: str, r: dict) -> None:
    print(f"\nFIGURE {name}: link down {DOWN_S:.0f} s; demonstrator shown gone "
          f"{r['gone_after_s']:.1f} s after the cut, pushing again {r['back_after_s']:.1f} s "
          f"after the link came up; demonstrator accepted (at cut, gone, before up, back) "
          f"{r['demo']}; a3c accepted (before, during, after) {r['a3c']}; refused "
          f"{r['refused']}" + (f"; intruder: {r['intruder']}; auth {r['auth']}, at the end "
                               f"{r['auth_end']}" if "auth" in r else ""))


def test_a_partitioned_demonstrator_reconnects_and_is_marked_gone_and_back(tmp_path):
    r = partition(tmp_path, curve=False)
    _report("netns partition", r)


def test_the_same_partition_with_curve_and_an_unknown_key_refused(tmp_path):
    r = partition(tmp_path, curve=True)
    _report("netns partition + CURVE", r)
    assert r["auth"]["refused"] >= 1 and r["auth"]["accepted"] >= 2
    # The demonstrator got back in with its key; every refusal was the intruder's one key
    # (its socket may try the handshake more than once within its timeout).
    assert r["auth_end"]["accepted"] >= r["auth"]["accepted"]
    assert len(r["auth_end"]["refused_keys"]) == 1
    assert sum(r["auth_end"]["refused_keys"].values()) == r["auth_end"]["refused"]
