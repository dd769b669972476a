"""A run's ``metrics.jsonl``: one JSON object per logged step, each step at most once.

A resumed run restarts from its last checkpoint, which is usually older than the last logged
step, so the steps between are trained (and logged) again. :class:`MetricsLog` opened with the
restored step first drops the lines past it (and a half-written last line of a killed run), by
an atomic rewrite, then appends: the file reads as one uninterrupted run.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


class MetricsLog:
    """Append-only JSON-lines log of training metrics (``record["step"]`` an int).

    ``resume_step``: the step training restarts from (0 or None for a fresh run); lines with a
    larger step are removed on open.
    """

    def __init__(self, path: str | os.PathLike, *, resume_step: int | None = None):
        self.path = Path(path)
        self.dropped = 0  # lines removed on open (past resume_step, or unreadable)
        if self.path.exists():
            self._truncate_after(int(resume_step or 0))
        self._file = open(self.path, "a")

    def _truncate_after(self, step: int) -> None:
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                record = json.loads(line)
                ok = isinstance(record, dict) and int(record["step"]) <= step
            except (ValueError, KeyError, TypeError):  # a line cut off by a kill
                ok = False
            if ok:
                kept.append(line)
            else:
                self.dropped += 1
        if self.dropped:
            tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
            tmp.write_text("".join(f"{line}\n" for line in kept))
            os.replace(tmp, self.path)

    def write(self, record: dict) -> None:
        """Append one record (flushed at once: a kill loses at most the line being written)."""
        if "step" not in record:
            raise ValueError(f"a metrics record needs a 'step', got keys {sorted(record)}")
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
