"""The plant port's rules with an injected transport and clock: the timeout from receipt on the plant clock, the clamp, late duplicates, vehicles served elsewhere, both pose forms."""

from __future__ import annotations

import numpy as np
import pytest
from interfaces.messages import Command, CommandBatch, Pose, PoseBatch
from livebus import FakeService
from services.plant.port import (
    DRIVING, HOLDING, NO_COMMAND, TIMED_OUT, PlantPort, PoseSample, served_indices,
)


MISSION_IDS = ("a", "b", "c", "d")


def make_port(ids=("b", "c"), pose_form="both", now=None, own_clock=False, deadline_s=None, clock_offset_s=0.0):
    svc, clock = FakeService(), now if now is not None else [0]
    port = PlantPort(svc, MISSION_IDS, ids, now_ns=lambda: clock[0], command_timeout_s=0.5, v_max_m_s=1.0,
                     w_max_rad_s=2.0, pose_form=pose_form, own_clock=own_clock, deadline_s=deadline_s,
                     clock_offset_s=clock_offset_s)
    return svc, port, clock


def command(vid: str, stamp_ns: int, v: float = 0.5, w: float = 0.1, hold: bool = False) -> Command:
    return Command(vehicle_id=vid, seq=0, stamp_ns=stamp_ns, v_m_s=v, w_rad_s=w, vx_m_s=0.0, vy_m_s=0.0,
                   pose_seq=-1, pose_stamp_ns=-1, tick=0, hold=hold)


def test_command_timeout_counts_from_receipt_on_the_plant_clock():
    svc, port, clock = make_port(deadline_s=0.1, clock_offset_s=1.2)
    assert port.commands().state.tolist() == [NO_COMMAND, NO_COMMAND]
    clock[0] = 10_000_000_000
    # stamped 1.2 s before by another machine's clock (within the layer's lag and the clocks'
    # offset bound of 1.2 s): receipt, not the stamp, starts the timeout
    port._on_command(command("b", stamp_ns=clock[0] - 1_200_000_000), svc.keys.command("b"), 0)
    c = port.commands(clock[0] + 499_000_000)
    assert c.state.tolist() == [DRIVING, NO_COMMAND] and c.v_m_s.tolist() == [0.5, 0.0]
    c = port.commands(clock[0] + 501_000_000)
    assert c.state.tolist() == [TIMED_OUT, NO_COMMAND] and c.v_m_s.tolist() == [0.0, 0.0]
    assert c.reason(0) == "command timeout" and c.reason(1) == "no command"


@pytest.mark.parametrize("own_clock, clock_offset_s, max_age_s", [(False, 0.0, 0.1), (False, 0.3, 0.4),
                                                                    (True, 0.3, 0.1)])
def test_a_command_later_than_the_safety_layers_lag_is_not_taken(own_clock, clock_offset_s, max_age_s):
    """The layer certified the command to act within its lag (0.1 s) of the stamp, from where the
    vehicles were then (a tick that was late, a link that held it back): taken later, it would
    start from a state the layer never checked. On the plant's own clock (the simulated time it
    publishes) the age is exact; on another machine's, the bound on the clocks' offset is
    allowed. A hold that old is still believed."""
    svc, port, clock = make_port(own_clock=own_clock, deadline_s=0.1, clock_offset_s=clock_offset_s)
    clock[0] = 20_000_000_000
    old = clock[0] - round((max_age_s + 0.01) * 1e9)
    port._on_command(command("b", stamp_ns=old), svc.keys.command("b"), 0)
    ids = MISSION_IDS
    n = len(ids)
    batch = CommandBatch(seq=0, stamp_ns=old, tick=3, vehicle_ids=ids, v_m_s=np.full(n, 0.5), w_rad_s=np.zeros(n),
                         vx_m_s=np.zeros(n), vy_m_s=np.zeros(n), pose_seq=np.full(n, -1),
                         pose_stamp_ns=np.full(n, -1), hold=np.array([False, False, True, False]))
    port._on_command_batch(batch, svc.keys.commands, 0)
    c = port.commands()
    assert c.state.tolist() == [NO_COMMAND, HOLDING]  # b: too old (both forms); c: the hold believed
    counts = svc.rejects.snapshot()
    assert counts.get("Command: too old") == 1 and counts.get("CommandBatch: too old") == 1, counts
    fresh = clock[0] - round((max_age_s - 0.01) * 1e9)
    port._on_command(command("b", stamp_ns=fresh), svc.keys.command("b"), 0)
    assert port.commands().state.tolist() == [DRIVING, HOLDING]
    assert port.commands().fresh.tolist() == [True, True]
    assert "the safety layer's lag 0.100 s" in svc.rejects._last_detail
    # in force until the timeout from receipt, but fresh only until stamp + lag (+ offset bound)
    later = port.commands(clock[0] + 20_000_000)
    assert later.state.tolist() == [DRIVING, HOLDING] and later.fresh.tolist() == [False, True]


def test_clamp_hold_late_duplicates_and_vehicles_served_elsewhere():
    svc, port, clock = make_port()
    port._on_command(command("b", 100, v=5.0, w=-9.0), svc.keys.command("b"), 0)
    c = port.commands()
    assert (c.v_m_s[0], c.w_rad_s[0]) == (1.0, -2.0) and port.clamped == 1
    assert any("clamped" in k for k in svc.rejects.snapshot())
    port._on_command(command("b", 50, v=0.1), svc.keys.command("b"), 0)  # older than the one held
    assert port.commands().v_m_s[0] == 1.0
    port._on_command(command("c", 200, hold=True), svc.keys.command("c"), 0)
    assert port.commands().state[1] == HOLDING and port.commands().v_m_s[1] == 0.0
    before = svc.rejects.snapshot()
    port._on_command(command("a", 300), svc.keys.command("a"), 0)  # another plant's vehicle
    assert svc.rejects.snapshot() == before and port.cmd_stamp_ns.tolist() == [100, 200]
    port._on_command(command("zz", 300), svc.keys.command("zz"), 0)
    assert svc.rejects.snapshot().get("Command: unknown vehicle") == 1


def test_command_batch_takes_our_entries_only():
    svc, port, clock = make_port(ids=("d", "b"))
    ids = ("a", "b", "c", "d", "x")
    n = len(ids)
    batch = CommandBatch(seq=0, stamp_ns=7, tick=3, vehicle_ids=ids, v_m_s=np.arange(n) * 0.1,
                         w_rad_s=np.zeros(n), vx_m_s=np.zeros(n), vy_m_s=np.zeros(n), pose_seq=np.full(n, -1),
                         pose_stamp_ns=np.full(n, -1),
                         hold=np.zeros(n, dtype=bool))
    port._on_command_batch(batch, svc.keys.commands, 0)
    c = port.commands()
    assert c.state.tolist() == [DRIVING, DRIVING]
    assert c.v_m_s == pytest.approx([0.3, 0.1])  # in the order of the backend's ids
    assert svc.rejects.snapshot().get("CommandBatch: unknown vehicle") == 1  # "x" only


def test_publish_both_forms_with_one_seq_per_vehicle():
    svc, port, clock = make_port(ids=("b", "c"), pose_form="both")
    state = np.array([[1.0, 2.0, 0.5], [3.0, 4.0, -0.5]])
    port.publish(PoseSample.of_all(5, state, np.zeros(2), np.zeros(2)))
    only_c = PoseSample(np.array([1]), np.array([9]), np.array([3.5]), np.array([4.5]), np.array([0.0]),
                        np.array([0.2]), np.array([0.0]))
    port.publish(only_c)
    batches = [m for k, m in svc.sent if isinstance(m, PoseBatch)]
    poses = [m for k, m in svc.sent if isinstance(m, Pose)]
    assert [b.vehicle_ids for b in batches] == [("b", "c"), ("c",)]
    assert batches[1].pose_seq.tolist() == [1] and batches[1].stamp_ns == 9
    assert [(p.vehicle_id, p.seq, p.stamp_ns) for p in poses] == [("b", 0, 5), ("c", 0, 5), ("c", 1, 9)]
    assert {k for k, m in svc.sent if isinstance(m, Pose)} == {svc.keys.plant_pose("b"), svc.keys.plant_pose("c")}


def test_served_vehicles_must_be_distinct_mission_vehicles():
    assert served_indices(MISSION_IDS, ("c", "a")).tolist() == [1, -1, 0, -1]
    with pytest.raises(ValueError, match="'q' is not in the mission"):
        served_indices(MISSION_IDS, ("q",))
    with pytest.raises(ValueError, match="'a' is given twice"):
        served_indices(MISSION_IDS, ("a", "a"))


def test_a_per_vehicle_copy_behind_the_batch_is_neither_taken_nor_counted():
    """The controller publishes each tick as a batch and per vehicle: the copy of an older tick
    in the other form is dropped without a word (it was once counted as 'too old' while 0.09 s
    old, against a limit of 1.5 s: a false rejection in every report)."""
    svc, port, clock = make_port()
    clock[0] = 10_000_000_000
    ids, n = MISSION_IDS, len(MISSION_IDS)
    batch = CommandBatch(seq=0, stamp_ns=clock[0], tick=3, vehicle_ids=ids, v_m_s=np.full(n, 0.5),
                         w_rad_s=np.zeros(n), vx_m_s=np.zeros(n), vy_m_s=np.zeros(n), pose_seq=np.full(n, -1),
                         pose_stamp_ns=np.full(n, -1), hold=np.zeros(n, dtype=bool))
    port._on_command_batch(batch, svc.keys.commands, 0)
    port._on_command(command("b", stamp_ns=clock[0] - 50_000_000, v=0.1), svc.keys.command("b"), 0)
    assert port.commands().v_m_s.tolist() == [0.5, 0.5]
    assert svc.rejects.total == 0, svc.rejects.snapshot()
    port._on_command(command("b", stamp_ns=clock[0] - 2_000_000_000), svc.keys.command("b"), 0)
    assert svc.rejects.total == 0, "a late copy is not 'too old' either: it is the batch's, already taken"
    port._on_command(command("b", stamp_ns=clock[0] + 1, v=0.2), svc.keys.command("b"), 0)
    port._on_command(command("b", stamp_ns=clock[0], v=0.3), svc.keys.command("b"), 0)  # same form, older
    assert svc.rejects.snapshot() == {"Command: stale": 1}


def test_a_deadline_no_wall_clock_command_can_meet_is_said_at_start(caplog):
    """safety.lag_s = 0 on a wall clock: every moving command would be refused as too old."""
    with caplog.at_level("WARNING", logger="test"):
        make_port(deadline_s=0.0)
    assert "the vehicles will not move" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="test"):
        make_port(deadline_s=0.0, own_clock=True)  # the simulated clock it publishes: exact
        make_port(deadline_s=0.1)
    assert "will not move" not in caplog.text
