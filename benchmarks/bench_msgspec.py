"""msgspec against our hand-written codec: encode + validate + decode, microseconds per message.

For Pose, Command, PoseBatch and CommandBatch (n = 10, 1000, 10000 entries) it times, best of
5 runs, our ``encode`` + ``try_decode`` (which validates) and the same messages as msgspec
Structs with the same constraints (``msgspec.Meta`` bounds and id patterns, unknown fields
forbidden, ``_t`` as the tag, finite floats checked in ``__post_init__``). A batch's arrays are
bytes buffers in both (msgspec has no numpy type): the numpy checks after decode are the same
code for both, so the batch rows compare the map, ids and buffer handling. Also prints the
payload sizes and one rejection reason of each.

    python benchmarks/bench_msgspec.py [--n 20000]

msgspec is not a dependency of the project: ``pip install msgspec`` (extra ``bench``).
"""

# no `from __future__ import annotations`: msgspec evaluates the Struct annotations, made in a function

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from interfaces.codec import encode, try_decode  # noqa: E402
from interfaces.messages import Command, CommandBatch, Pose, PoseBatch  # noqa: E402

from bench_codec import per_call_us  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

try:
    import msgspec
except ImportError:  # reported, not a traceback
    msgspec = None


def msgspec_types() -> dict[str, Any]:
    """The four messages as msgspec Structs, constraints as in interfaces/messages.py."""
    Meta = msgspec.Meta
    Vid = Annotated[str, Meta(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.\-]+$")]
    U64 = Annotated[int, Meta(ge=0)]  # msgspec bounds must fit int64; msgpack ints stop at 2**64 - 1 anyway
    Stamp = Annotated[int, Meta(ge=0, le=2**63 - 1)]
    Pos = Annotated[float, Meta(ge=-1e6, le=1e6)]
    Head = Annotated[float, Meta(ge=-1e4, le=1e4)]
    opts = {"tag_field": "_t", "forbid_unknown_fields": True, "frozen": True}

    def finite(obj: Any, names: tuple[str, ...]) -> None:
        for name in names:
            if not math.isfinite(getattr(obj, name)):
                raise ValueError(f"field '{name}': not finite")

    class MPose(msgspec.Struct, tag="Pose", **opts):
        _v: int
        vehicle_id: Vid
        seq: U64
        stamp_ns: Stamp
        x_m: Pos
        y_m: Pos
        theta_rad: Head
        v_m_s: float
        w_rad_s: float

        def __post_init__(self) -> None:
            finite(self, ("v_m_s", "w_rad_s"))

    class MCommand(msgspec.Struct, tag="Command", **opts):
        _v: int
        vehicle_id: Vid
        seq: U64
        stamp_ns: Stamp
        v_m_s: float
        w_rad_s: float
        vx_m_s: float
        vy_m_s: float
        pose_seq: Annotated[int, Meta(ge=-1)]
        pose_stamp_ns: Annotated[int, Meta(ge=-1, le=2**63 - 1)]
        tick: U64
        hold: bool

        def __post_init__(self) -> None:
            finite(self, ("v_m_s", "w_rad_s", "vx_m_s", "vy_m_s"))

    class MPoseBatch(msgspec.Struct, tag="PoseBatch", **opts):
        _v: int
        seq: U64
        stamp_ns: Stamp
        vehicle_ids: Annotated[list[Vid], Meta(max_length=100_000)]
        pose_seq: bytes
        pose_stamp_ns: bytes
        x_m: bytes
        y_m: bytes
        theta_rad: bytes
        v_m_s: bytes
        w_rad_s: bytes

    class MCommandBatch(msgspec.Struct, tag="CommandBatch", **opts):
        _v: int
        seq: U64
        stamp_ns: Stamp
        tick: U64
        vehicle_ids: Annotated[list[Vid], Meta(max_length=100_000)]
        v_m_s: bytes
        w_rad_s: bytes
        vx_m_s: bytes
        vy_m_s: bytes
        pose_seq: bytes
        pose_stamp_ns: bytes
        hold: bytes

    return {"Pose": MPose, "Command": MCommand, "PoseBatch": MPoseBatch, "CommandBatch": MCommandBatch}


def samples(stamp: int) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = [
        ("Pose", Pose("v12", 123456, stamp, 12.345678, -98.7654321, 1.2345, 0.987, -0.123)),
        ("Command", Command("v12", 123456, stamp, 0.987, -0.123, 0.3, 0.9, 123455, stamp - 1_000_000, 98765, False)),
    ]
    rng = np.random.default_rng(0)
    for n in (10, 1000, 10_000):
        ids = tuple(f"ugv{i}" for i in range(n))
        f = lambda: rng.uniform(-100, 100, n)  # noqa: E731
        out.append((f"PoseBatch n={n}", PoseBatch(7, stamp, ids, np.arange(n), np.full(n, stamp), f(), f(),
                                                  rng.uniform(-3, 3, n), f(), f())))
        out.append((f"CommandBatch n={n}", CommandBatch(7, stamp, 9, ids, f(), f(), f(), f(), np.arange(n),
                                                        np.full(n, stamp), np.zeros(n, dtype=bool))))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20_000, help="calls per run for Pose and Command (batches fewer)")
    args = ap.parse_args()
    if msgspec is None:
        print("error: msgspec is not installed (pip install msgspec)", file=sys.stderr)
        return 2
    types = msgspec_types()
    print(f"msgspec {msgspec.__version__}; best of 5, us per message\n")
    print("| message | ours enc / dec+validate / total | msgspec enc / dec+validate / total | bytes ours / msgspec |")
    print("|---|---|---|---|")
    for label, msg in samples(time.time_ns()):
        name = label.split()[0]
        size = len(getattr(msg, "vehicle_ids", ()))
        calls = max(20, args.n // max(1, size // 10))
        payload = encode(msg)
        cls = types[name]
        enc_m = msgspec.msgpack.Encoder()
        dec_m = msgspec.msgpack.Decoder(cls)
        obj = dec_m.decode(payload)  # our wire bytes decode as msgspec's Struct: the same format
        ours_e = per_call_us(lambda: encode(msg), calls)
        ours_d = per_call_us(lambda: try_decode(type(msg), payload), calls)
        ms_e = per_call_us(lambda: enc_m.encode(obj), calls)
        ms_d = per_call_us(lambda: dec_m.decode(payload), calls)
        print(f"| {label} | {ours_e:.2f} / {ours_d:.2f} / {ours_e + ours_d:.2f} | "
              f"{ms_e:.2f} / {ms_d:.2f} / {ms_e + ms_d:.2f} | {len(payload)} / {len(enc_m.encode(obj))} |")
    bad = msgspec.msgpack.encode({**msgspec.msgpack.decode(encode(samples(1)[0][1])), "x_m": float("nan")})
    try:
        types["Pose"].__call__  # noqa: B018
        msgspec.msgpack.Decoder(types["Pose"]).decode(bad)
        ms_reason = "(accepted)"
    except msgspec.ValidationError as exc:
        ms_reason = str(exc)
    print(f"\nrejection of x_m = NaN: ours {try_decode(Pose, bad).reason!r}; msgspec {ms_reason!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
