"""analysis.jsondoc: standard JSON out of documents with non-finite numbers."""

import json
import math

import pytest

from analysis import jsondoc


def test_non_finite_numbers_anywhere_become_null():
    doc = {
        "a": math.inf,
        "b": [1.0, -math.inf, (math.nan, 2)],
        "c": {"d": float("nan"), "e": "x"},
        "f": 3,
    }
    assert jsondoc.finite(doc) == {
        "a": None,
        "b": [1.0, None, [None, 2]],
        "c": {"d": None, "e": "x"},
        "f": 3,
    }
    text = jsondoc.dumps(doc, sort_keys=True)
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"not JSON: {c}"))["b"][1] is None


def test_what_is_still_not_json_is_refused():
    with pytest.raises(TypeError):
        jsondoc.dumps({"a": object()})
