"""Documents as standard JSON: ``Infinity`` and ``NaN`` are not JSON (strict readers such as
jq and JavaScript's ``JSON.parse`` refuse them), so a non-finite number is written as null."""

from __future__ import annotations

import json
import math


def finite(obj):
    """``obj`` with every non-finite float (nested in dicts, lists, tuples) replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj


def dumps(obj, **kwargs) -> str:
    """``json.dumps`` of :func:`finite` of ``obj``; refuses what is still not JSON."""
    return json.dumps(finite(obj), allow_nan=False, **kwargs)
