"""results.jsonl lines, DESIGN.md's results schema: one writer for every file that holds them.

The live service's `[log] results_jsonl`, the demo's results-live.jsonl (from the flight log's
/results) and `onboard replay --out` all write :func:`results_line`; the live ones and the flight
log's /results add `latency_ms` (capture -> result sent), rounded once, here
(:func:`results_record`).  A number that is not finite is written as null (`json_finite`):
``json.dumps`` writes NaN as a bare ``NaN``, which is not JSON (strict readers refuse the line),
and ``allow_nan=False`` alone would raise in the service and end the flight.
"""

from __future__ import annotations

import json
from typing import Any

from onboard.json_finite import finite


def results_record(result: Any, *, latency_ms: float | None = None) -> dict:
    """A result (`FrameResult`) as its results line has it: DESIGN.md's keys and, live,
    `latency_ms`."""
    d = result.to_json_dict()
    if latency_ms is not None:
        d["latency_ms"] = round(float(latency_ms), 3)
    return d


def results_line(record: dict) -> str:
    """One results.jsonl line (no newline) of a record (`results_record`, or a row of the flight
    log's /results): the pose left out, as DESIGN.md's schema has none, and no NaN."""
    return json.dumps(finite({k: v for k, v in record.items() if k != "pose"}), allow_nan=False)
