"""A site's grid-connection limit (``fedcharge serve --site-limit-kw``): the setpoints of an hour never add up
to more than the limit.

The controllers ask for their EVs' power (kW, > 0 charges, < 0 discharges); where the charging asked for is more
than the limit plus what the discharging EVs give back, the charging EVs are served in order of urgency, the
least slack first (hours to departure left over once the energy still needed is charged at full power), each
getting what it asked for while room is left, the next one the rest. Discharging EVs keep their setpoints:
their power gives room to the charging ones.
"""

from __future__ import annotations

from collections.abc import Sequence


def allocate_kw(requests_kw: Sequence[float], slack_h: Sequence[float], limit_kw: float | None,
                fixed_kw: float = 0.0) -> list[float]:
    """The setpoints (kW) for ``requests_kw`` under ``limit_kw`` (None: no limit), the sum of the others the hour
    already holds being ``fixed_kw``: discharges as asked, charges the least ``slack_h`` first until the room
    (``limit_kw - fixed_kw`` plus the discharges) is used up. Ties keep the order given."""
    if len(requests_kw) != len(slack_h):
        raise ValueError("one slack per request")
    if limit_kw is None:
        return [float(r) for r in requests_kw]
    out = [min(float(r), 0.0) for r in requests_kw]
    room = float(limit_kw) - float(fixed_kw) - sum(out)
    for i in sorted((i for i, r in enumerate(requests_kw) if r > 0), key=lambda i: slack_h[i]):
        give = min(float(requests_kw[i]), max(room, 0.0))
        out[i] = give
        room -= give
    return out
