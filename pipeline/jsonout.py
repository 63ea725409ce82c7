"""Strict JSON (RFC 8259) for ``summary.json`` and every ``--json`` output.

Python's :func:`json.dumps` writes ``NaN`` and ``Infinity`` by default, which no strict
parser reads.  Here a value that is not a finite number (a metric a filter does not have,
an undefined statistic) is written as ``null``; numpy scalars and arrays become plain
numbers and lists, paths become strings.
"""

import json
import math
from pathlib import PurePath


def plain(obj):
    """``obj`` with every non-finite float replaced by None, numpy values made plain, and
    tuples made lists (recursively).

    Raises
    ------
    TypeError
        For an object that is neither a container, a string, a path nor convertible with
        ``float()``.
    """
    if obj is None or isinstance(obj, bool | str | int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, PurePath):
        return str(obj)
    if hasattr(obj, "tolist"):  # numpy scalar or array (bool_, int64, float32, ndarray)
        return plain(obj.tolist())
    return plain(float(obj))


def dumps(obj, **kwargs):
    """``json.dumps`` of :func:`plain` ``(obj)``, refusing NaN (``allow_nan=False``)."""
    return json.dumps(plain(obj), allow_nan=False, **kwargs)
