"""Plain JSON values from engine results: the one cleaner the ledger, the compare report and the lab tasks share.

Strict JSON (`json.dumps(..., allow_nan=False)`) has no NaN, no tuples and no numpy types; engine results have
all three. `jsonable` maps them onto JSON's types and refuses anything else, so a value that cannot be stored
fails where it is cleaned, not later inside `json.dumps`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

__all__ = ["jsonable"]


def jsonable(x: object) -> object:
    """`x` as JSON types only: mappings to dicts with str keys, tuples, lists and numpy arrays to lists, numpy
    scalars to bool/int/float, NaN and +-inf to None. TypeError for anything else (e.g. an object, a set)."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if x is None or isinstance(x, str | bool):
        return x
    if isinstance(x, int):
        return int(x)
    if isinstance(x, float):
        return float(x) if math.isfinite(x) else None
    tolist = getattr(x, "tolist", None)  # numpy arrays and scalars (np.bool_, np.int64, np.float32, ...)
    if callable(tolist):
        return jsonable(tolist())
    raise TypeError(f"{x!r} ({type(x).__name__}) has no JSON form")
