"""The deployment recipes in deploy/: the Slurm batch script run on this machine with stand-ins
for ``srun`` and ``scontrol`` (each job step runs here, on loopback, with CURVE keys), and the
systemd units checked by ``systemd-analyze verify`` with every pi-a3c command line they start
parsed by the real CLI."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from parameter_server.checkpoint import load_checkpoint
from tests.test_server_processes import REPO, free_port

SBATCH = REPO / "deploy" / "slurm" / "pi-a3c.sbatch"
UNITS = REPO / "deploy" / "systemd"

FAKE_SRUN = """#!/usr/bin/env bash
# srun stand-in: drop srun's own --options, run the step here.
while [ $# -gt 0 ] && [[ "$1" == --* ]]; do shift; done
exec "$@"
"""
FAKE_SCONTROL = """#!/usr/bin/env bash
# scontrol stand-in: 'show hostnames A,B' prints one name a line.
[ "$1 $2" = "show hostnames" ] || exit 2
tr ',' '\\n' <<< "$3"
"""


def test_the_sbatch_script_is_valid_bash():
    assert subprocess.run(["bash", "-n", str(SBATCH)]).returncode == 0


@pytest.mark.slow  # a server and two worker pools for 30 s
def test_the_slurm_script_trains_with_keys_on_a_stand_in_allocation(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, body in (("srun", FAKE_SRUN), ("scontrol", FAKE_SCONTROL)):
        (bin_dir / name).write_text(body)
        (bin_dir / name).chmod(0o755)
    run_dir = tmp_path / "run"
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
               SLURM_JOB_NODELIST="localhost,localhost", SLURM_JOB_ID="77",
               SLURM_CPUS_PER_TASK="2", PI_A3C_ROOT=str(REPO),
               PI=str(Path(sys.executable).parent / "pi-a3c"), KEYS=str(tmp_path / "keys"),
               RUN_DIR=str(run_dir), DURATION="30s", BIND_HOST="127.0.0.1",
               PORT=str(free_port()), STATS_PORT=str(free_port()), A3C_PER_NODE="1",
               DEMOS_PER_NODE="1", EXTRA_TRAIN="--t-max 10 --rollouts 8 --depth 4")
    started = time.monotonic()
    job = subprocess.run(["bash", str(SBATCH)], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=240)
    assert job.returncode == 0, job.stdout + job.stderr
    assert "stats: " in job.stdout and "--key-name workers" in job.stdout
    assert (tmp_path / "keys" / "clients" / "workers.key_secret").exists()
    ckpt = load_checkpoint(run_dir)
    roles = ckpt.counters["roles"]
    assert roles["a3c"]["accepted"] > 0 and roles["demonstrator"]["accepted"] > 0, roles
    assert {"a3c-localhost", "demo-localhost"} <= set(ckpt.counters["workers"])
    print(f"\nFIGURE slurm stand-in: {ckpt.version} updates in "
          f"{time.monotonic() - started:.0f} s (a3c {roles['a3c']['accepted']}, demonstrator "
          f"{roles['demonstrator']['accepted']})")


def _env_file(path: Path) -> dict[str, str]:
    values = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            key, _, value = line.partition("=")
            values[key] = value
    return values


def _exec_start(unit: Path, values: dict[str, str], instance: str = "") -> str:
    """The unit's ExecStart as systemd would hand it to /bin/sh -c (specifiers, then
    ${VAR}s, then $$ as $), without the shell's own expansion."""
    line = next(l for l in unit.read_text().splitlines() if l.startswith("ExecStart="))
    command = line.split("=", 1)[1]
    command = command.replace("%i", instance).replace("%H", "host")
    command = re.sub(r"\$\{(\w+)\}", lambda m: values[m.group(1)], command)
    command = command.replace("$$", "$")
    assert command.startswith("/bin/sh -c '") and command.endswith("'"), command
    return command[len("/bin/sh -c '"):-1]


def test_systemd_units_verify_and_their_command_lines_parse(tmp_path):
    values = _env_file(UNITS / "pi-a3c.env")
    values["PI_A3C"] = str(Path(sys.executable).parent / "pi-a3c")
    values["RUN_DIR"] = str(tmp_path / "run")
    commands = {
        "server": _exec_start(UNITS / "pi-a3c-server.service", values),
        "planner": _exec_start(UNITS / "pi-a3c-planner.service", values),
    }
    for role in ("a3c", "demonstrator"):
        role_values = {**values, **_env_file(UNITS / f"workers-{role}.env")}
        commands[role] = _exec_start(UNITS / "pi-a3c-workers@.service", role_values, role)
    for name, command in commands.items():
        # --help after the real options: the CLI parses them all (an unknown option or a
        # bad value fails) and then prints the help instead of starting anything.
        done = subprocess.run(["/bin/sh", "-c", command + " --help"], capture_output=True,
                              text=True, timeout=60)
        assert done.returncode == 0 and "Usage:" in done.stdout, (name, command, done.stderr)
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze is not installed: the units were parsed, not verified")
    for unit in UNITS.glob("*.service"):
        shutil.copy(unit, tmp_path / unit.name)
    shutil.copy(UNITS / "pi-a3c-workers@.service", tmp_path / "pi-a3c-workers@a3c.service")
    units = [str(tmp_path / n) for n in ("pi-a3c-server.service", "pi-a3c-planner.service",
                                         "pi-a3c-workers@a3c.service")]
    done = subprocess.run(["systemd-analyze", "verify", "--man=no", *units],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
