"""The decision log: one JSON line per decision, appended before the answer leaves.

Why JSON lines and not SQLite: a decision is one `os.write` of one line to a file opened
with O_APPEND (about 5 us, no transaction, no lock), which the kernel holds as soon as the
call returns, so a `kill -9` of the gateway loses nothing that was answered; a reader needs
no library (`jq`, `grep`), rotation is a rename, and a torn last line after a power cut is
recognisable and skippable. A background thread `fdatasync`s the file every `flush_ms`
(100 ms), which bounds what a power cut can lose. Past `max_bytes` the file is rotated:
`decisions.jsonl` -> `decisions.jsonl.1` -> ... -> `.{backups}` (the oldest is dropped).
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic_core import to_json

if TYPE_CHECKING:
    from .config import GatewaySettings

__all__ = ["DecisionLog", "open_log", "read_log"]


class DecisionLog:
    """Append-only JSON-lines file with periodic fsync and size rotation; thread-safe."""

    def __init__(self, path: Path | str, *, flush_ms: float = 100.0,
                 max_bytes: int = 64_000_000, backups: int = 5) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._flush_s = flush_ms / 1e3
        self._max_bytes = max_bytes
        self._backups = backups
        self._lock = threading.Lock()
        self._fd = self._open()
        self._size = os.fstat(self._fd).st_size
        self._dirty = False
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="decision-log-fsync",
                                         daemon=True)
        self._flusher.start()

    def _open(self) -> int:
        return os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def append(self, record: dict[str, Any]) -> None:
        """Write one record; when this returns, a crash of this process cannot lose it."""
        line = to_json(record, fallback=str) + b"\n"  # pydantic-core: ~5x json.dumps
        with self._lock:
            if self._fd < 0:
                raise RuntimeError("the decision log is closed")
            if self._size and self._size + len(line) > self._max_bytes:
                self._rotate()
            view = memoryview(line)
            while view:  # a regular file takes it in one write; loop for the pathological case
                view = view[os.write(self._fd, view):]
            self._size += len(line)
            self._dirty = True

    def _rotate(self) -> None:
        os.fdatasync(self._fd)
        os.close(self._fd)
        if self._backups == 0:
            self.path.unlink(missing_ok=True)
        else:
            for i in range(self._backups - 1, 0, -1):
                older = self.path.with_name(f"{self.path.name}.{i}")
                if older.exists():
                    older.replace(self.path.with_name(f"{self.path.name}.{i + 1}"))
            self.path.replace(self.path.with_name(f"{self.path.name}.1"))
        self._fd = self._open()
        self._size = 0

    def flush(self) -> None:
        """fsync now (the background thread does this every flush_ms)."""
        with self._lock:
            if self._fd < 0 or not self._dirty:
                return
            fd = os.dup(self._fd)  # sync outside the lock: appends never wait for the disk
            self._dirty = False
        try:
            os.fdatasync(fd)
        finally:
            os.close(fd)

    def _flush_loop(self) -> None:
        while not self._stop.wait(self._flush_s):
            self.flush()

    def close(self) -> None:
        self._stop.set()
        self._flusher.join(timeout=2.0)
        with self._lock:
            if self._fd >= 0:
                os.fdatasync(self._fd)
                os.close(self._fd)
                self._fd = -1


def read_log(path: Path | str) -> list[dict[str, Any]]:
    """The records of one log file, skipping a torn last line."""
    records = []
    with open(path, "rb") as handle:
        for raw in handle:
            try:
                records.append(json.loads(raw))
            except json.JSONDecodeError:
                continue
    return records


def open_log(settings: GatewaySettings) -> DecisionLog | None:
    """The decision log the settings ask for (`log_path`, `log_flush_ms`, rotation), or None."""
    if settings.log_path is None:
        return None
    return DecisionLog(settings.log_path, flush_ms=settings.log_flush_ms,
                       max_bytes=settings.log_max_bytes, backups=settings.log_backups)
