"""Key-expression matching for recorded channels: Zenoh's own (``zenoh.KeyExpr``), not a copy.

A recording's topics are the Zenoh keys the messages were put on, so a filter is a Zenoh key
expression with Zenoh's grammar: ``*`` one whole chunk, ``**`` any number of chunks (even none),
``$*`` part of a chunk (``ugv$*``). Importing and using zenoh costs about 3 ms (25 ms cold), small
beside numpy's import, so the offline tools use it too.
"""

from __future__ import annotations

from typing import Callable, Sequence

import zenoh


def key_expr(expr: str) -> zenoh.KeyExpr:
    """``expr`` as a Zenoh key expression (canonised: ``a/**/**`` is ``a/**``).

    ValueError names the expression and Zenoh's reason (``ugv*`` is not one: Zenoh writes
    ``ugv$*``).
    """
    if not isinstance(expr, str) or not expr:
        raise ValueError(f"key expression {expr!r}: must be a non-empty string")
    try:
        return zenoh.KeyExpr.autocanonize(expr)
    except zenoh.ZError as exc:
        reason = str(exc).split(" at /")[0]  # drop the Rust source location
        raise ValueError(f"key expression {expr!r}: {reason}") from None


def key_matches(expr: str, key: str) -> bool:
    """True when the key expression ``expr`` includes the key (or expression) ``key``."""
    return key_expr(expr).includes(key_expr(key))


def matcher(keys: str | Sequence[str] | None) -> Callable[[str], bool] | None:
    """A cached predicate for "``key`` is included in any of ``keys``"; None when ``keys`` is None.

    A name that starts with ``/`` is a derived Foxglove topic (``/scene``, ``/plot/...``), not a
    Zenoh key: it matches that topic exactly. Every other expression is checked here (ValueError
    names a bad one), before any key is matched.
    """
    if keys is None:
        return None
    given = [keys] if isinstance(keys, str) else list(keys)
    topics = {x for x in given if isinstance(x, str) and x.startswith("/")}
    exprs = [key_expr(x) for x in given if x not in topics]
    cache: dict[str, bool] = {}

    def match(key: str) -> bool:
        hit = cache.get(key)
        if hit is None:
            if key in topics:
                hit = True
            else:
                try:
                    k = zenoh.KeyExpr(key)
                except zenoh.ZError:  # not a Zenoh key (a derived Foxglove topic not asked for)
                    hit = False
                else:
                    hit = any(x.includes(k) for x in exprs)
            cache[key] = hit
        return hit

    return match
