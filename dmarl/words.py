"""Counts as people read them: ``counted(1, "drone")`` is ``1 drone``, ``counted(2, "drone")``
``2 drones``, in the lines dmarl prints (they said ``1 drones (drone_0)``, ``1 pictures``
and ``1 problem(s)``). JSON keys are not words: they stay as they are. Imports: nothing.
"""

from __future__ import annotations


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` and ``noun`` in the number ``n`` asks for: the singular for 1, else ``plural``
    (default: ``noun`` with an s at its end, ``mission episode`` -> ``mission episodes``;
    give it where that is wrong, ``counted(n, "entry", "entries")``)."""
    return f"{n} {noun if n == 1 else (noun + 's' if plural is None else plural)}"
