"""fieldeval.io's JSON writers against the standard library's encoder (a second implementation)."""

from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fieldeval.io import compact_json_bytes, dumps_json, json_bytes, to_jsonable

leaves = st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False) | st.text(max_size=8)
documents = st.recursive(leaves, lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner,
                                                                                            max_size=5), max_leaves=60)


@settings(max_examples=200, deadline=None)
@given(documents)
def test_json_bytes_are_the_standard_encoders(doc):
    expected = json.dumps(to_jsonable(doc), sort_keys=True, indent=2, allow_nan=False) + "\n"
    assert json_bytes(doc, batch=3) == expected.encode() == dumps_json(doc).encode()
    assert json.loads(compact_json_bytes(doc)) == json.loads(expected)


def test_to_jsonable_converts_and_shares_what_needs_no_change():
    plain = {"a": [1, 2.5, "x", None, True], "b": {"c": []}}
    assert to_jsonable(plain) is plain and to_jsonable(plain)["a"] is plain["a"]
    mixed = {"a": (1, np.float64(0.5)), 3: [np.int32(4), float("nan"), math.inf], "d": np.array([1.0, 2.0]),
             "e": np.bool_(True), "f": [1, 2]}
    out = to_jsonable(mixed)
    assert out == {"a": [1, 0.5], "3": [4, None, None], "d": [1.0, 2.0], "e": True, "f": [1, 2]}
    assert out["f"] is mixed["f"] and type(out["3"][0]) is int and type(out["e"]) is bool
