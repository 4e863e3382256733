"""Where the test suite's CPU goes: per test, the wall time and the CPU of the worker and of the
processes it started (every service, tool and router a test starts and waits for).

As a pytest plugin (one JSON line per test, appended to $LBCS_SUITE_CPU, default
/tmp/lbcs-suite-cpu.jsonl; any number of xdist workers):

    PYTHONPATH=benchmarks ./test.sh -p suite_cpu

Then the table, by file and the heaviest tests:

    .venv/bin/python benchmarks/suite_cpu.py [/tmp/lbcs-suite-cpu.jsonl] [--top 25]

A process's CPU counts once it has been waited for (getrusage's RUSAGE_CHILDREN): a system that a
module fixture starts is counted in the test that stops it. Figures: benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterator

DEFAULT_PATH = "/tmp/lbcs-suite-cpu.jsonl"


def _cpu_s() -> tuple[float, float]:
    """(this process, its waited-for children): user + system seconds."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, children.ru_utime + children.ru_stime


try:
    import pytest
except ImportError:  # the report below needs no pytest
    pytest = None  # type: ignore[assignment]

if pytest is not None:
    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item: Any, nextitem: Any) -> Iterator[None]:
        wall0, (own0, children0) = time.monotonic(), _cpu_s()
        yield
        own1, children1 = _cpu_s()
        row = {"id": item.nodeid, "wall_s": time.monotonic() - wall0, "own_cpu_s": own1 - own0,
               "children_cpu_s": children1 - children0, "worker": os.environ.get("PYTEST_XDIST_WORKER"),
               "end_unix_s": time.time()}
        with open(os.environ.get("LBCS_SUITE_CPU", DEFAULT_PATH), "a", encoding="utf-8") as out:
            out.write(json.dumps(row) + "\n")


def report(rows: list[dict[str, Any]], top: int) -> str:
    """The totals, the files by CPU and the ``top`` heaviest tests."""
    cpu = lambda r: r["own_cpu_s"] + r["children_cpu_s"]  # noqa: E731
    files: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0, 0.0])
    for r in rows:
        f = files[r["id"].split("::")[0]]
        f[0], f[1], f[2] = f[0] + cpu(r), f[1] + r["wall_s"], f[2] + 1
    lines = [f"{len(rows)} tests: {sum(map(cpu, rows)):.0f} CPU-s "
             f"({sum(r['children_cpu_s'] for r in rows):.0f} in started processes), "
             f"{sum(r['wall_s'] for r in rows):.0f} worker-s", "", "  CPU-s  worker-s  tests  file"]
    for name, (c, w, n) in sorted(files.items(), key=lambda kv: -kv[1][0])[:top]:
        lines.append(f"{c:7.1f}  {w:8.1f}  {n:5.0f}  {name}")
    lines += ["", "  CPU-s  wall-s  test"]
    lines += [f"{cpu(r):7.1f}  {r['wall_s']:6.1f}  {r['id']}" for r in sorted(rows, key=cpu, reverse=True)[:top]]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("path", nargs="?", default=os.environ.get("LBCS_SUITE_CPU", DEFAULT_PATH),
                        help=f"the plugin's JSON lines (default $LBCS_SUITE_CPU or {DEFAULT_PATH})")
    parser.add_argument("--top", type=int, default=25, help="files and tests listed (default 25)")
    args = parser.parse_args(argv)
    try:
        rows = [json.loads(line) for line in Path(args.path).read_text(encoding="utf-8").splitlines() if line]
    except (OSError, ValueError) as exc:
        print(f"suite_cpu: error: {args.path}: {exc}", file=sys.stderr)
        return 2
    print(report(rows, args.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
