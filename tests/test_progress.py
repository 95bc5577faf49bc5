"""Progress of long commands: a click bar on a terminal, plain periodic lines otherwise."""
from __future__ import annotations

import io
import os
import pty
import select
import subprocess
import sys
from pathlib import Path

from experiments.progress import Progress, format_seconds


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_plain_lines_every_interval_with_rate_and_time_left():
    clock, out = Clock(), io.StringIO()
    with Progress(200, "games", stream=out, every_s=10.0, clock=clock) as bar:
        for _ in range(50):  # 50 games in 25 s: 2 per second
            clock.now += 0.5
            bar.advance()
    lines = out.getvalue().splitlines()
    assert lines == ["games: 20/200 (10%), 2.00/s, about 1m30s left",
                     "games: 40/200 (20%), 2.00/s, about 1m20s left"]


def test_a_short_or_disabled_job_prints_nothing():
    clock, out = Clock(), io.StringIO()
    with Progress(5, stream=out, clock=clock) as bar:
        for _ in range(5):
            clock.now += 1.0
            bar.advance()
    assert out.getvalue() == "" and bar.done == 5
    off = Progress(5, stream=out, enabled=False, every_s=0.0)
    off.advance()
    assert out.getvalue() == "" and off.done == 0
    assert bar.line() == "games: 5/5 (100%), 1.00/s, done in 5s"


def test_format_seconds():
    assert [format_seconds(s) for s in (0, 59.4, 61, 3599, 3720)] == \
        ["0s", "59s", "1m01s", "59m59s", "1h02m"]


def test_play_on_a_terminal_draws_a_bar():
    # The real thing: the CLI with its stderr on a pseudo-terminal.
    main, child = pty.openpty()
    exe = Path(sys.executable).with_name("pi-a3c")
    proc = subprocess.Popen([str(exe), "play", "--agents", "rule-based,static", "--games",
                             "12"], stdin=subprocess.DEVNULL, stdout=child, stderr=child,
                            close_fds=True)
    os.close(child)
    chunks = []
    while True:
        ready, _, _ = select.select([main], [], [], 60)
        if not ready:
            proc.kill()
            raise AssertionError("pi-a3c play printed nothing for 60 s")
        try:
            data = os.read(main, 4096)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(main)
    assert proc.wait(timeout=60) == 0
    text = b"".join(chunks).decode(errors="replace")
    assert "games" in text and "12/12" in text and "[####" in text and "100%" in text
    assert "win 12 / tie 0 / loss 0" in text
