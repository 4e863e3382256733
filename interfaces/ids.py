"""What an identifier is: a vehicle id, a service or instance name, a key prefix chunk.

One definition for the scenario, the keys and the messages: an id is a key chunk, so it may hold
only ASCII letters, digits, '_', '.' and '-' (no Zenoh wildcards or separators, no Unicode
letters that ``str.isalnum`` would let through).
"""

from __future__ import annotations

ID_PATTERN = r"^[A-Za-z0-9_.\-]+$"
ID_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")
ID_MAX_LEN = 128
_WILDCARDS = frozenset("*$#?")


def id_problem(value: object) -> str | None:
    """Why ``value`` is not an identifier (None: it is one)."""
    if not isinstance(value, str) or not value:
        return "must be a non-empty string"
    bad = sorted(set(value) - ID_CHARS)
    if bad:
        hint = " (wildcards *, $, #, ? are not allowed)" if _WILDCARDS.intersection(bad) else ""
        return f"contains {''.join(bad)!r}; use ASCII letters, digits, '_', '.', '-'{hint}"
    if len(value) > ID_MAX_LEN:
        return f"longer than {ID_MAX_LEN} characters"
    return None
