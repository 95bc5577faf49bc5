"""Progress of long, countable jobs (games played, boards analysed, runs of an experiment).

``with Progress(200, "games") as bar: ... bar.advance()``. On a terminal it is a click
progress bar (done/total, percent, rate, time left) on stderr; when stderr is not a terminal
(a log file, CI, a pipe) it writes a plain line every ``every_s`` seconds instead, and
nothing for a job that ends sooner, so short runs and machine-read stdout stay clean::

    games: 37/200 (18%), 2.1/s, about 1m17s left

It only counts: the caller says when one more unit is done (``advance``), from whatever loop
or callback it runs (``env.play.run_games``'s ``on_game``, say)."""
from __future__ import annotations

import sys
import time
from typing import IO, Callable


def format_seconds(seconds: float) -> str:
    """``"45s"``, ``"3m05s"``, ``"1h02m"``."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class Progress:
    """Counts ``total`` units of ``label`` (see the module docstring).

    ``enabled=False`` makes every call a no-op; ``tty`` overrides the terminal test (None:
    ``stream.isatty()``); ``clock`` is the time source (tests pass their own)."""

    def __init__(self, total: int, label: str = "games", stream: IO[str] | None = None,
                 every_s: float = 10.0, enabled: bool = True, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if total < 0:
            raise ValueError(f"total must be >= 0, got {total}")
        self.total = total
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.every_s = every_s
        self.enabled = enabled and total > 0
        self.tty = (hasattr(self.stream, "isatty") and self.stream.isatty()) if tty is None \
            else tty
        self.clock = clock
        self.done = 0
        self._start = clock()
        self._last_line = self._start
        self._bar = None

    def __enter__(self) -> Progress:
        if self.enabled and self.tty:
            import click

            self._bar = click.progressbar(length=self.total, label=self.label,
                                          file=self.stream, show_pos=True, show_eta=True,
                                          show_percent=True,
                                          item_show_func=self._rate_text)
            self._bar.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def rate(self) -> float:
        """Units per second so far."""
        elapsed = self.clock() - self._start
        return self.done / elapsed if elapsed > 0 else 0.0

    def _rate_text(self, _item=None) -> str:
        return f"{self.rate():.2f}/s"

    def line(self) -> str:
        """The plain progress line."""
        rate = self.rate()
        text = f"{self.label}: {self.done}/{self.total} ({self.done / self.total:.0%})"
        text += f", {rate:.2f}/s"
        if 0 < self.done < self.total and rate > 0:
            text += f", about {format_seconds((self.total - self.done) / rate)} left"
        elif self.done >= self.total:
            text += f", done in {format_seconds(self.clock() - self._start)}"
        return text

    def advance(self, n: int = 1) -> None:
        if not self.enabled:
            return
        self.done += n
        if self._bar is not None:
            self._bar.update(n, self.done)
            return
        now = self.clock()
        if now - self._last_line >= self.every_s:
            self._last_line = now
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self._bar is not None:
            bar, self._bar = self._bar, None
            bar.__exit__(None, None, None)


__all__ = ["Progress", "format_seconds"]
