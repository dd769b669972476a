"""Ways an Orbax step directory gets corrupted, injected as they happen (truncation, deletion)."""

from __future__ import annotations

import shutil


def truncate_params(step_dir):
    """Cut the params' three largest (data) files to half their size."""
    files = sorted((p for p in (step_dir / "params").rglob("*") if p.is_file()),
                   key=lambda p: p.stat().st_size)  # fmt: skip
    for f in files[-3:]:
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def truncate_meta(step_dir):
    """Cut every file of the meta item to its first 5 bytes (a half-written JSON)."""
    for f in (step_dir / "meta").rglob("*"):
        if f.is_file():
            f.write_bytes(f.read_bytes()[:5])


def remove_params(step_dir):
    """Delete the params item."""
    shutil.rmtree(step_dir / "params")
