"""Checks of output paths, made before any work so a bad path never costs a run."""

from __future__ import annotations

import os
from pathlib import Path

from hil.errors import ConfigError


def _nearest_existing(path: Path) -> Path:
    parent = path.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    return parent


def output_file(path: str | Path, option: str, *, make_parents: bool = True) -> Path:
    """path, when a file can be written there (make_parents: the writer creates missing
    parent directories; else the parent must exist)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{option} {path}: is a directory; give a file name")
    if not make_parents and not p.absolute().parent.is_dir():
        raise ConfigError(f"{option} {path}: directory {p.absolute().parent} does not exist")
    parent = _nearest_existing(p)
    if not parent.is_dir():
        raise ConfigError(f"{option} {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"{option} {path}: directory {parent} is not writable")
    return p


def output_dir(path: str | Path, option: str) -> Path:
    """path, when it is (or can be created as) a writable directory."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{option} {path}: exists and is not a directory")
    base = p if p.is_dir() else _nearest_existing(p)
    if not base.is_dir():
        raise ConfigError(f"{option} {path}: {base} is not a directory")
    if not os.access(base, os.W_OK):
        raise ConfigError(f"{option} {path}: directory {base} is not writable")
    return p
