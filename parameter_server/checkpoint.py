"""Checkpoints: weights, optimizer state, version and counters, written atomically.

A checkpoint is a ``torch.save`` of a plain dict (tensors, numbers, strings, lists, dicts only,
so ``torch.load(weights_only=True)`` reads it)::

    {"format": FORMAT, "version": int, "weights": {name: float32 tensor},
     "optimizer": Adam state_dict, "optimizer_layout": [[name, shape], ...],
     "counters": StatsBook.to_state(), "saved_at": unix time, "meta": {...}}

Files are ``<dir>/ckpt-<version:09d>.pt``; writing goes to a temp file in the same directory,
is flushed and fsynced, then renamed over the final name (``os.replace`` is atomic on POSIX), so
a reader never sees a half-written checkpoint, even if the server is killed mid-write.
``latest_checkpoint(dir)`` finds the newest; ``resolve_checkpoint`` accepts a file, a checkpoint
directory or a run directory. ``load_weights(path)`` is what ``eval`` needs.

## Integrity
Every member of the archive carries a CRC-32 that ``torch.load`` never checks (a flipped bit
in a weight loads without complaint). ``load_checkpoint`` reads every member against its CRC
first (``zipfile.testzip``: about as fast as reading the file) and refuses a file that fails,
is truncated or is not this format (``DamagedCheckpoint``). Given a directory (a checkpoint
or a run directory) it takes the newest checkpoint that passes and logs one warning per
newer one it skips, so a damaged newest file neither blocks ``--resume`` nor is loaded; since
a damaged file is never loaded, its damage is never saved again.
"""
from __future__ import annotations

import logging
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

log = logging.getLogger("parameter_server")

FORMAT = "pi-a3c-parameter-server/1"
_NAME = re.compile(r"^ckpt-(\d{9,})\.pt$")


class DamagedCheckpoint(ValueError):
    """A checkpoint file that fails its checks (CRC, truncation, format); says which and why."""


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint."""

    path: Path
    version: int
    weights: dict[str, np.ndarray]
    optimizer: dict[str, Any]
    optimizer_layout: list[tuple[str, tuple[int, ...]]]
    counters: dict[str, Any]
    saved_at: float
    meta: dict[str, Any]


def checkpoint_path(directory: Path, version: int) -> Path:
    """Where the checkpoint of ``version`` lives in ``directory``."""
    return Path(directory) / f"ckpt-{version:09d}.pt"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same directory and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    # fsync the directory so the rename itself survives a crash.
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save_checkpoint(directory: Path, version: int, weights: Mapping[str, np.ndarray],
                    optimizer_state: Mapping[str, Any],
                    optimizer_layout: list[tuple[str, tuple[int, ...]]],
                    counters: Mapping[str, Any], saved_at: float,
                    meta: Mapping[str, Any] | None = None, keep: int = 3) -> Path:
    """Write one checkpoint atomically and keep only the newest ``keep`` (0 keeps all)."""
    import io

    payload = {
        "format": FORMAT, "version": int(version),
        "weights": {k: torch.from_numpy(np.array(v, dtype=np.float32, copy=True))
                    for k, v in weights.items()},
        "optimizer": dict(optimizer_state),
        "optimizer_layout": [[name, list(shape)] for name, shape in optimizer_layout],
        "counters": dict(counters), "saved_at": float(saved_at), "meta": dict(meta or {}),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = checkpoint_path(directory, version)
    atomic_write_bytes(path, buf.getvalue())
    if keep > 0:
        for old in list_checkpoints(directory)[:-keep]:
            old.unlink(missing_ok=True)
    return path


def set_aside_newer(directory: Path, version: int, label: str) -> list[Path]:
    """Move the checkpoints of ``directory`` newer than ``version`` into
    ``directory/superseded-<label>/`` and return their new paths.

    A server resumed from an older checkpoint into the same run directory starts a new line
    of versions: without this, its pruning (oldest versions first) would delete the newer
    checkpoints of the abandoned line, and ``latest_checkpoint`` would pick one of them over
    the run's own next checkpoint. Set aside, they are kept and can still be resumed from."""
    newer = [p for p in list_checkpoints(directory)
             if int(_NAME.match(p.name).group(1)) > version]
    if not newer:
        return []
    target = Path(directory) / f"superseded-{label}"
    target.mkdir(parents=True, exist_ok=True)
    moved = []
    for path in newer:
        dest = target / path.name
        os.replace(path, dest)
        moved.append(dest)
    return moved


def list_checkpoints(directory: Path) -> list[Path]:
    """Checkpoint files in ``directory``, oldest version first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(directory: Path) -> Path | None:
    """The newest checkpoint in ``directory``, or None."""
    found = list_checkpoints(directory)
    return found[-1] if found else None


def resolve_checkpoint(path: Path) -> Path:
    """A checkpoint file from a file, a checkpoint directory or a run directory."""
    path = Path(path)
    if path.is_file():
        return path
    for directory in (path, path / "checkpoints"):
        found = latest_checkpoint(directory)
        if found is not None:
            return found
    raise FileNotFoundError(f"no checkpoint at {path} (nor ckpt-*.pt in it or its checkpoints/)")


def load_checkpoint(path: Path) -> Checkpoint:
    """Load and validate a checkpoint: a file (refused with ``DamagedCheckpoint`` when it
    fails a check), or a checkpoint or run directory (its newest checkpoint that passes, with
    a warning for each newer one skipped; ``DamagedCheckpoint`` when none passes)."""
    path = Path(path)
    if path.is_file():
        return _load_file(path)
    candidates: list[Path] = []
    for directory in (path, path / "checkpoints"):
        candidates = list_checkpoints(directory)
        if candidates:
            break
    if not candidates:
        resolve_checkpoint(path)  # raises its FileNotFoundError
    skipped: list[str] = []
    for candidate in reversed(candidates):
        try:
            ckpt = _load_file(candidate)
        except DamagedCheckpoint as exc:
            log.warning("skipping a damaged checkpoint: %s", exc)
            skipped.append(str(exc))
            continue
        if skipped:
            log.warning("using %s (version %d), the newest checkpoint that passes its checks; "
                        "%d newer one(s) skipped", candidate, ckpt.version, len(skipped))
        return ckpt
    raise DamagedCheckpoint(f"no checkpoint in {path} passes its checks: "
                            + "; ".join(skipped))


def _verify_archive(path: Path) -> None:
    """Every member of the zip read against its CRC-32 (and the archive's structure)."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise DamagedCheckpoint(f"{path} is damaged: unreadable archive ({exc})") from None
    if bad is not None:
        raise DamagedCheckpoint(f"{path} is damaged: member {bad} fails its CRC-32 check")


def _load_file(path: Path) -> Checkpoint:
    # Say what the file is not, in our words: torch's own errors are a byte value ("101")
    # for text, or advice to retry with weights_only=False, which would run the file's code.
    if not zipfile.is_zipfile(path):
        raise DamagedCheckpoint(f"{path} is not a {FORMAT} checkpoint: not a PyTorch archive "
                                f"(a checkpoint is the zip file torch.save writes; a "
                                f"truncated one is not one either)")
    _verify_archive(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        raise DamagedCheckpoint(f"{path} is not a {FORMAT} checkpoint: a zip archive that is "
                                f"not a PyTorch file of tensors and plain data (it is not "
                                f"loaded further: that could run code from it)") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise DamagedCheckpoint(f"{path} is not a {FORMAT} checkpoint: a PyTorch file without "
                                f"this project's format tag")
    try:
        weights = {}
        for name, t in data["weights"].items():
            arr = t.numpy()
            if arr.dtype != np.float32 or not np.isfinite(arr).all():
                raise DamagedCheckpoint(f"{path}: weight {name!r} is not finite float32")
            weights[name] = arr
        layout = [(str(n), tuple(int(d) for d in s)) for n, s in data["optimizer_layout"]]
        return Checkpoint(path=path, version=int(data["version"]), weights=weights,
                          optimizer=data["optimizer"], optimizer_layout=layout,
                          counters=data["counters"], saved_at=float(data["saved_at"]),
                          meta=data.get("meta", {}))
    except (KeyError, TypeError, AttributeError) as exc:
        raise DamagedCheckpoint(f"{path} is a damaged {FORMAT} checkpoint: "
                                f"{type(exc).__name__} {exc}") from None


def load_weights(path: Path) -> tuple[int, dict[str, np.ndarray]]:
    """``(version, weights)`` of a checkpoint: all an evaluator needs."""
    ckpt = load_checkpoint(path)
    return ckpt.version, ckpt.weights
