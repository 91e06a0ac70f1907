"""Atomic writes: an artifact is either complete on disk or absent."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` then rename the temporary file onto ``path``.

    The temporary file lives in the destination folder, so the rename is atomic on POSIX.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    return write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


MANIFEST = "manifest.json"


@contextlib.contextmanager
def staged_folder(out: str | os.PathLike, tool: str):
    """Write a run folder atomically: ``with staged_folder(out, tool) as tmp:`` fills ``tmp`` (a
    sibling ``<out>.partial-<pid>``), which replaces ``out`` only when the block ends without error.
    An existing ``out`` must be empty or a previous folder whose ``manifest.json`` names ``tool`` (a
    user's files are never deleted). On error the partial folder is removed."""
    from koopman_uq.exceptions import ConfigError

    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise ConfigError(f"--out {out} exists and is not a folder; choose another RUN_DIR")
        if any(out.iterdir()):
            try:
                found = json.loads((out / MANIFEST).read_text(encoding="utf-8")).get("tool")
            except (OSError, ValueError, AttributeError):
                found = None
            if found != tool:
                raise ConfigError(f"--out {out} exists and is not a {tool!r} run folder (no {MANIFEST} "
                                  "naming it); choose an empty or new RUN_DIR")
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.parent / f"{out.name}.partial-{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir()
    try:
        yield partial
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    if out.exists():
        os.replace(out, old)
    os.replace(partial, out)
    shutil.rmtree(old, ignore_errors=True)
