"""Small durable files of the service: fsync'd writes, whole-or-nothing replacement, compact strict JSON.

The lab's task records and results and its dataset records are such files; a kill -9 or a power cut leaves
either the old content or the new one, never a torn file.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import uuid
from pathlib import Path

from umm_engine.jsonable import jsonable


def now_iso() -> str:
    """UTC time, ISO 8601 with milliseconds (as the ledger writes it)."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def write_synced(path: Path, data: bytes | bytearray) -> None:
    """Write a file and fsync it (durable before it is renamed into place)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write(path: Path, data: bytes | bytearray) -> None:
    """Write a whole file or nothing: tmp beside it, fsync, os.replace."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    write_synced(tmp, data)
    os.replace(tmp, path)


def json_bytes(doc: object) -> bytes:
    """Compact strict JSON of `doc` (cleaned by `umm_engine.jsonable`: numpy to lists, NaN to null)."""
    return json.dumps(jsonable(doc), allow_nan=False, separators=(",", ":")).encode()
