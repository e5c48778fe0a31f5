"""The fault report: one row per fault tried, and the Markdown table of them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable


# --------------------------------------------------------------------------------------------
# Report rows


@dataclass(frozen=True, slots=True)
class FaultRow:
    """One fault tried: what the service did, what was lost, the figures, and the verdict."""

    group: str
    fault: str
    did: str
    lost: str
    ok: bool
    figures: dict = field(default_factory=dict)


def render_table(rows: Iterable[FaultRow], *, title: str = "Fault injection report") -> str:
    rows = list(rows)
    lines = [f"# {title}", "",
             f"{sum(r.ok for r in rows)} of {len(rows)} faults handled as intended "
             "(goal: nothing lost but the frames during the outage; every drop counted).", "",
             "| group | fault | what the service did | what was lost | ok |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.group} | {r.fault} | {r.did} | {r.lost} | {'yes' if r.ok else '**NO**'} |")
    return "\n".join(lines) + "\n"
