"""Crash-safe JSON-lines records: every line reaches the file in one ``write`` system call.

The run records (``agent<i>.jsonl``, ``ground.jsonl``, ``truth.jsonl``) are appended with
:class:`JsonlWriter`: each record is encoded to one complete line and handed to the kernel
with a single ``os.write`` on a file opened ``O_APPEND`` (no user-space buffer). A process
killed with ``kill -9`` therefore leaves every line it completed intact and no partial
line; nothing is lost that ``write`` returned for (the page cache survives the process).
Readers still skip a cut last line (a full disk, a power cut).
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Any


class JsonlWriter:
    """Append-only JSON-lines file; :meth:`write` is thread-safe and crash-safe (module
    docstring). ``truncate``: start the file empty instead of appending."""

    def __init__(self, path: str | Path, *, truncate: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (os.O_TRUNC if truncate else 0)
        self._fd: int | None = os.open(self.path, flags, 0o644)
        self._lock = threading.Lock()
        self.lines = 0

    @property
    def closed(self) -> bool:
        return self._fd is None

    def write(self, record: dict[str, Any], **dumps: Any) -> None:
        """Append ``record`` as one line (``json.dumps`` keyword arguments in ``dumps``);
        ignored after :meth:`close`."""
        data = (json.dumps(record, **dumps) + "\n").encode()
        with self._lock:
            if self._fd is None:
                return
            view = memoryview(data)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            self.lines += 1

    def flush(self) -> None:
        """Nothing is buffered here (kept for file-like callers)."""

    def close(self) -> None:
        """Close the file (idempotent)."""
        with self._lock:
            fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
