"""Train/validation split by recording session.

The release cuts one session into several `_rNN` files; neighbouring pieces share scenery, so a
file-level random split (as GNM's data_split.py does) leaks near-duplicates into validation. Here a
whole session goes to one side, decided by a hash of its name: stable across machines, runs and
dataset growth (adding a session never moves another one).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable


def session_unit(session: str) -> float:
    """Deterministic pseudo-uniform number in [0, 1) from the session name (sha256)."""
    digest = hashlib.sha256(session.encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def split_sessions(sessions: Iterable[str], val_fraction: float) -> tuple[list[str], list[str]]:
    """(train, val) sorted session lists; a session is val iff session_unit < val_fraction.

    With >= 2 sessions and val_fraction > 0 both sides get at least one: if the hash put none in
    val, the session with the smallest unit value moves there; if none in train, the largest
    moves back. val_fraction 0 or one session: all train (val is empty: the caller reports it
    if validation was asked for).
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    names = sorted(set(sessions))
    units = {s: session_unit(s) for s in names}
    val = {s for s in names if units[s] < val_fraction}
    if len(names) >= 2 and val_fraction > 0:
        by_unit = sorted(names, key=lambda s: (units[s], s))
        if not val:
            val = {by_unit[0]}
        if len(val) == len(names):
            val.discard(by_unit[-1])
    return [s for s in names if s not in val], sorted(val)
