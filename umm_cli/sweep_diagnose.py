"""`umm sweep` of a `[diagnose]` spec: the model lab's diagnose over many datasets on the same Dask cluster.

The spec's file patterns are resolved relative to the spec's folder (sorted, each file once); each dataset is one
task (a diagnose takes seconds, the task overhead milliseconds) keyed by its path, size and modification time
(pure: an unchanged file is not diagnosed twice on a long-lived cluster), `retries=2`; rows are collected by
dataset, so nothing counts twice. The engine half is umm_engine.evaluate.diagnose_sweep.
"""

from __future__ import annotations

import glob
import hashlib
import sys
from collections.abc import Sequence
from pathlib import Path


def resolve(patterns: Sequence[str], base: Path) -> list[str]:
    """The files the patterns match (relative ones from `base`), sorted, each once; ValueError naming a pattern
    that matches nothing."""
    out: list[str] = []
    for i, pat in enumerate(patterns):
        full = pat if Path(pat).is_absolute() else str(base / pat)
        hits = sorted(p for p in glob.glob(full, recursive=True) if Path(p).is_file())
        if not hits:
            raise ValueError(f"diagnose.datasets[{i}] = {pat!r}: matches no file (from {base})")
        out.extend(h for h in hits if h not in out)
    return out


def dataset_key(path: str, candidates: Sequence[str] | None) -> str:
    """A stable task key: the dataset's path, size and mtime, and the candidates."""
    st = Path(path).stat()
    text = repr((str(Path(path).resolve()), st.st_size, st.st_mtime_ns, tuple(candidates or ())))
    return "umm-diagnose-" + hashlib.sha256(text.encode()).hexdigest()[:24]


def diagnose_task(path: str, candidates: Sequence[str] | None) -> dict:
    """The Dask task: one dataset's row."""
    from umm_engine.evaluate.diagnose_sweep import diagnose_row

    return diagnose_row(path, candidates)


def run_diagnose(client, paths: Sequence[str], candidates: Sequence[str] | None, *, progress: bool) -> dict[str, dict]:
    """{dataset path: row}, every dataset exactly once; a task that fails outright is a failed row."""
    from distributed import as_completed
    from tqdm import tqdm

    keys = [dataset_key(p, candidates) for p in paths]
    futures = client.map(diagnose_task, paths, [candidates] * len(paths), key=keys, retries=2, pure=True)
    path_of = {f.key: p for f, p in zip(futures, paths, strict=True)}
    rows: dict[str, dict] = {}
    with tqdm(total=len(paths), file=sys.stderr, disable=not progress, unit="dataset", desc="umm diagnose") as bar:
        for fut in as_completed(futures):
            try:
                row = fut.result()
            except Exception as exc:
                row = {"dataset": path_of[fut.key], "status": "failed", "message": f"task failed: {exc}"}
            fut.release()
            if row["dataset"] not in rows:
                rows[row["dataset"]] = row
                bar.update(1)
    return rows
