"""Zenoh-style key-expression matching, for filtering recorded channels by key."""

from __future__ import annotations

import fnmatch
from typing import Callable, Sequence


def key_matches(expr: str, key: str) -> bool:
    """Zenoh-style match: ``*`` is one non-empty chunk, ``**`` any number of chunks (even 0)."""
    e, k = expr.split("/"), key.split("/")

    def rec(i: int, j: int) -> bool:
        if i == len(e):
            return j == len(k)
        if e[i] == "**":
            return any(rec(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        if e[i] == "*":
            return bool(k[j]) and rec(i + 1, j + 1)
        if "*" in e[i]:  # chunk with a partial wildcard, e.g. "ugv*"
            return fnmatch.fnmatchcase(k[j], e[i]) and rec(i + 1, j + 1)
        return e[i] == k[j] and rec(i + 1, j + 1)

    return rec(0, 0)


def matcher(keys: str | Sequence[str] | None) -> Callable[[str], bool] | None:
    """A cached predicate for ``key_matches(any of keys, key)``; None when ``keys`` is None."""
    if keys is None:
        return None
    exprs = [keys] if isinstance(keys, str) else list(keys)
    cache: dict[str, bool] = {}

    def match(key: str) -> bool:
        hit = cache.get(key)
        if hit is None:
            hit = cache[key] = any(key_matches(x, key) for x in exprs)
        return hit

    return match
