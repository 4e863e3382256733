"""Old, replayed and conflicting input is refused and named (issue 20 §3); a LinkHealth is
believed only from the live bridge that serves the vehicle (§2)."""

from __future__ import annotations

import numpy as np

from services.core.vehicle_input import (
    CONFLICT, DUPLICATE, LATE_COPY, NEWER, SAME_AGAIN, STALE, LinkOwners, order_code, order_codes,
)


def test_order_codes_name_stale_duplicate_conflict_and_benign_repeats():
    held_stamp = np.array([10, 10, 10, 10, 10, -1])
    held = (np.array([1.0, 1.0, 1.0, 1.0, 1.0, np.nan]),)
    held_seq = np.array([5, 5, 5, 5, 5, -1])
    held_form = np.array([1, 1, 1, 0, 1, -1], dtype=np.int8)
    stamp = np.array([11, 9, 10, 10, 10, 0])
    values = (np.array([2.0, 1.0, 1.0, 1.0, 7.0, 3.0]),)
    seq = np.array([6, 4, 5, 5, 5, 0])
    codes = order_codes(held_stamp, held, held_seq, held_form, stamp, values, seq, 1)
    assert codes.tolist() == [NEWER, STALE, DUPLICATE, SAME_AGAIN, CONFLICT, NEWER]
    late = order_codes(held_stamp[:1], (held[0][:1],), held_seq[:1], held_form[:1], np.array([9]),
                       (np.array([0.5]),), np.array([4]), 0)
    assert late.tolist() == [LATE_COPY]  # older, other form: not taken (taken() is False), not counted
    # a paused plant re-sending its frozen instant: a new seq, the same pose
    assert order_codes(held_stamp[:1], (held[0][:1],), held_seq[:1], held_form[:1], np.array([10]),
                       (np.array([1.0]),), np.array([6]), 1).tolist() == [SAME_AGAIN]


def test_order_code_is_the_scalar_form_of_order_codes():
    assert order_code(10, (1.0, 2.0), 3, 0, 11, (5.0, 5.0), 4, 0) == NEWER
    assert order_code(10, (1.0, 2.0), 3, 0, 9, (1.0, 2.0), 3, 0) == STALE
    # older, in the other form (a plant publishing both: the per-vehicle copy after the next batch)
    assert order_code(10, (1.0, 2.0), 3, 1, 9, (1.0, 2.0), 2, 0) == LATE_COPY
    assert order_code(10, (1.0, 2.0), 3, 0, 10, (1.0, 2.0), 3, 0) == DUPLICATE
    assert order_code(10, (1.0, 2.0), 3, 0, 10, (1.0, 2.5), 3, 0) == CONFLICT
    assert order_code(10, (1.0, 2.0), 3, 1, 10, (1.0, 2.0), 3, 0) == SAME_AGAIN


def test_link_health_only_from_the_live_bridge_that_serves_the_vehicle():
    live = {"bridge-a"}
    owners = LinkOwners(lambda inst: inst in live)
    assert owners.refuse("ugv0", "")[0] == "LinkHealth: not from a live bridge"
    assert owners.refuse("ugv0", "bridge-a") is None
    live.add("bridge-b")
    assert owners.refuse("ugv0", "bridge-b")[0] == "LinkHealth: not the vehicle's bridge"
    live.discard("bridge-a")  # the first bridge died; its successor takes the vehicle over
    assert owners.refuse("ugv0", "bridge-b") is None
