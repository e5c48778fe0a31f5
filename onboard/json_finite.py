"""JSON with no NaN in it: every number that is not finite written as null.

``json.dumps`` writes a NaN as a bare ``NaN``, which is not JSON (strict readers refuse the line,
``allow_nan=False`` raises instead), and a figure with nothing to score (a pooled F1 over frames
with nobody in them) or a value out of range is NaN.  The results files (live and replayed) and
``onboard eval --json`` go through :func:`finite`, so none of them raises or writes invalid JSON.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any


def finite(v: Any) -> Any:
    """`v` with every NaN or infinity, at any depth of dicts, lists, tuples and dataclasses, as
    None (JSON null)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite(x) for x in v]
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return finite(dataclasses.asdict(v))
    return v
