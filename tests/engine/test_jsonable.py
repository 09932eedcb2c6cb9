"""The one JSON cleaner (umm_engine/jsonable.py): engine results become strict JSON, anything else is refused."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from umm_engine.jsonable import jsonable


def test_numpy_nan_and_tuples_become_strict_json() -> None:
    doc = {
        1: (np.float64(0.5), np.float32(math.inf), np.int64(3), np.bool_(True)),
        "arr": np.array([[1.0, math.nan], [-math.inf, 2.0]]),
        "plain": [None, "text", True, 2, -0.0],
        "nested": {"nan": float("nan")},
    }
    out = jsonable(doc)
    assert out == {
        "1": [0.5, None, 3, True],
        "arr": [[1.0, None], [None, 2.0]],
        "plain": [None, "text", True, 2, -0.0],
        "nested": {"nan": None},
    }
    assert type(out["1"][2]) is int and type(out["1"][3]) is bool and type(out["1"][0]) is float
    json.dumps(out, allow_nan=False)  # strict JSON accepts it


def test_what_has_no_json_form_is_refused_by_name() -> None:
    with pytest.raises(TypeError, match="set"):
        jsonable({"x": [{1, 2}]})
    with pytest.raises(TypeError, match="object"):
        jsonable(object())
