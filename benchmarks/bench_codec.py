"""Codec micro-benchmark: encode and decode microseconds per Pose and Command, payload bytes.

Run: python benchmarks/bench_codec.py [--n 100000]
"""

from __future__ import annotations

import argparse
import time
from typing import Any, Callable

from interfaces.codec import encode, try_decode
from interfaces.messages import Command, Pose


def per_call_us(fn: Callable[[], Any], n: int, repeats: int = 5) -> float:
    """Best of ``repeats`` runs of ``n`` calls, microseconds per call."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def bench(msg: Any, n: int) -> tuple[float, float, int]:
    payload = encode(msg)
    assert try_decode(type(msg), payload).msg == msg
    return per_call_us(lambda: encode(msg), n), per_call_us(lambda: try_decode(type(msg), payload), n), len(payload)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="calls per run")
    n = parser.parse_args().n
    stamp = time.time_ns()
    msgs = [
        Pose("v12", 123456, stamp, 12.345678, -98.7654321, 1.2345, 0.987, -0.123),
        Command("v12", 123456, stamp, 0.987, -0.123, 0.3, 0.9, 123455, stamp - 1_000_000, 98765, False),
    ]
    print(f"{'message':<10} {'encode_us':>10} {'decode_us':>10} {'bytes':>6}")
    for msg in msgs:
        enc, dec, size = bench(msg, n)
        print(f"{type(msg).__name__:<10} {enc:>10.2f} {dec:>10.2f} {size:>6}")


if __name__ == "__main__":
    main()
