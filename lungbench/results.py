"""Saving results: atomic writes and the run cache.

Every file is written to a temporary file in the same folder, then renamed over the target,
so an interrupted bench never leaves a truncated table. Finished runs are stored under
``<out>/runs/<key>.json`` and reused when the same key comes again.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd


def atomic_write_bytes(path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"cannot store {type(x).__name__} in a result")


def write_json(path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=True, default=_json_default, allow_nan=True))


def read_json(path):
    with open(path) as fh:
        return json.load(fh)


def write_table(path, rows) -> pd.DataFrame:
    """Rows (list of dicts or a DataFrame) to CSV, atomically."""
    df = rows if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))
    atomic_write_text(path, df.to_csv(index=False))
    return df


def read_table(path) -> pd.DataFrame:
    return pd.read_csv(path)


class RunCache:
    """Finished runs by key under ``folder`` (one JSON per run)."""

    def __init__(self, folder):
        self.folder = Path(folder)

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.json"

    def get(self, key: str):
        p = self.path(key)
        if p.exists():
            try:
                return read_json(p)
            except (OSError, json.JSONDecodeError):
                return None  # a damaged entry is recomputed
        return None

    def put(self, key: str, record: dict) -> None:
        write_json(self.path(key), record)
