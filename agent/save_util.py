"""Reading and writing Skybridge's torch files (policies and checkpoints), in one place, as
Stable-Baselines3's ``common/save_util.py`` keeps its own: atomic writes, and a safe load
(``weights_only=True``: no pickled code runs) that checks the file's format string."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import torch


def _atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """``write`` into a temporary file beside ``path``, synced, then renamed over ``path``: a
    crash leaves either the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_save(state: dict[str, Any], path: str | Path) -> Path:
    """``torch.save`` to ``path`` so that a crash leaves either the old file or the new one."""
    return _atomic_write(path, lambda file: torch.save(state, file))


def atomic_write_text(text: str, path: str | Path) -> Path:
    """``path.write_text(text)`` so that a crash leaves either the old file or the new one."""
    return _atomic_write(path, lambda file: file.write(text.encode()))


def load_file(path: str | Path, expected_format: str | tuple[str, ...]) -> dict[str, Any]:
    """Load a Skybridge torch file of ``expected_format`` (one or several) safely; raise
    ``ValueError`` for anything else."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable Skybridge file ({exc})") from None
    formats = (expected_format,) if isinstance(expected_format, str) else expected_format
    if not isinstance(state, dict) or state.get("format") not in formats:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"{path}: expected a {' or '.join(formats)} file, found {found!r}")
    return state
