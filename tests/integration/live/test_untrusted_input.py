"""Issue 20 §1-§3: no single message loses a mission. One running system (mission, plant,
controller as real processes on loopback Zenoh) takes, from an outside session, forged Clocks,
plain puts of every control input, and replayed, duplicated and conflicting poses: each is
rejected and counted by reason in the health of the service that got it, and the mission ends
as it would have (succeeded, collision-free, the scenario's arrival radius, few missed ticks)."""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from interfaces.codec import encode, try_decode
from interfaces.messages import (
    Clock, ControllerStatus, Health, Impairment, LinkHealth, Mission, MissionOutcome, MissionStatus, ParamChange,
    PoseBatch,
)
from interfaces.scenario import load_scenario, scenario_to_dict
from livebus import ROOT, Bus, Latest, wait_for
from sim_plant.analysis.arrival import scenario_arrival_radius_m

pytestmark = pytest.mark.integration

SHORT = str(ROOT / "scenarios" / "short_mission.toml")
SCN = load_scenario(SHORT)


class System:
    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.clock, self.status, self.outcome, self.health, self.ctrl, self.imp = (Latest() for _ in range(6))
        bus.subscribe(bus.keys.clock, Clock, self.clock)
        bus.subscribe(bus.keys.mission_status, MissionStatus, self.status)
        bus.subscribe(bus.keys.mission_outcome, MissionOutcome, self.outcome)
        bus.subscribe(bus.keys.health_all, Health, self.health)
        bus.subscribe(bus.keys.controller_status, ControllerStatus, self.ctrl)
        bus.subscribe(bus.keys.impairment, Impairment, self.imp)

    def now_ns(self) -> int:
        c = self.clock.last(self.bus.keys.clock)
        return c.stamp_ns if c else 0

    def reasons(self, service: str) -> dict[str, int]:
        h = self.health.last(self.bus.keys.health(service))
        return dict(h.rejected_by_reason) if h else {}

    def wait_reason(self, service: str, reason: str, timeout_s: float = 15.0) -> None:
        wait_for(lambda: self.reasons(service).get(reason, 0) > 0, timeout_s,
                 f"{service} to count {reason!r} (it counts {self.reasons(service)})")

    def mission_id(self) -> str:
        return self.status.last(self.bus.keys.mission_status).mission_id


@pytest.fixture(scope="module")
def system(tmp_path_factory, request):
    bus = Bus(tmp_path_factory.mktemp("untrusted"), prefix="lbcs/untrusted")
    sys_ = System(bus)
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", SHORT, *common)
    bus.spawn("plant", "plant", *common, "--speedup", "2", "--start-paused")
    bus.spawn("controller", "controller", *common)
    wait_for(lambda: sys_.now_ns() > 3e9, 120, "3 s of mission time")
    yield sys_
    bus.close()
    for name in bus.procs:
        print(f"----- {name} log -----\n{bus.log(name)}")


def test_forged_clocks_are_rejected_counted_and_time_goes_on(system):
    """One Clock 1000 s ahead naming the real plant, a burst of 5, and one from no live plant."""
    keys = system.bus.keys
    plant = system.clock.last(keys.clock).instance
    pub = system.bus.publisher(keys.clock, Clock)
    ahead = system.now_ns() + 1000 * 10**9
    pub.put(Clock(seq=0, stamp_ns=ahead, speedup=2.0, paused=False, instance=plant))
    time.sleep(0.5)
    for k in range(5):
        pub.put(Clock(seq=1 + k, stamp_ns=ahead + k * 10**9, speedup=2.0, paused=False, instance=plant))
    for k in range(3):  # (a put is not acknowledged: a few, so that one arrives on a loaded machine)
        pub.put(Clock(seq=9 + k, stamp_ns=system.now_ns() + 10**7, speedup=2.0, paused=False, instance="ghost-1"))
        time.sleep(0.2)
    pub.close()
    for service in ("controller", "mission"):
        system.wait_reason(service, "Clock: jump ahead")
        system.wait_reason(service, "Clock: not from a live plant")
    missed = system.ctrl.last(keys.controller_status).missed_ticks
    t = system.now_ns()
    wait_for(lambda: system.now_ns() > t + 2e9, 30, "2 more s of mission time")
    cs = system.ctrl.last(keys.controller_status)
    assert cs.missed_ticks - missed < 20 and cs.missed_ticks < 100, cs.missed_ticks  # main: ~20,000
    assert not cs.stale, f"vehicles held after the forged clocks: {cs.stale}"
    assert (cs.stamp_ns - t) < 100e9


def test_plain_puts_of_control_inputs_change_nothing(system):
    """Impairment drop 1.0 put twice on impairment/set, a LinkHealth 'MANUAL' from a 'bridge'
    that serves no vehicle, a ParamChange record the controller never made, another Mission."""
    bus, keys = system.bus, system.bus.keys
    mission_id = system.mission_id()
    imp = system.imp.last(keys.impairment)
    drop = replace(imp, drop_prob=1.0, seq=imp.seq + 1)
    token = bus.session.liveliness().declare_token(keys.alive("bridge", "fake-bridge"))
    try:
        for _ in range(2):
            bus.put_raw(keys.impairment_set, encode(drop))
        link = LinkHealth(seq=0, stamp_ns=system.now_ns(), vehicle_id=SCN.vehicle_ids[0], connected=True,
                          heartbeat_age_s=0.1, mode="MANUAL", armed=True, system_id=1, instance="fake-bridge")
        for _ in range(3):
            bus.put_raw(keys.link(SCN.vehicle_ids[0]), encode(replace(link, stamp_ns=system.now_ns())))
            time.sleep(0.2)
        bus.put_raw(keys.param, encode(ParamChange(
            seq=0, stamp_ns=system.now_ns(), mission_id=mission_id, name="controller.beta", value_json="12",
            applied=True, reason="", from_tick=1, from_stamp_ns=system.now_ns())))
        other = scenario_to_dict(SCN)
        other["name"] = "hijack"
        bus.put_raw(keys.mission, encode(Mission(seq=0, stamp_ns=0, mission_id="hijack", scenario=other)))
        system.wait_reason("mission", "Impairment: plain put ignored")
        system.wait_reason("controller", "LinkHealth: vehicle not served by a bridge")
        system.wait_reason("mission", "LinkHealth: vehicle not served by a bridge")
        system.wait_reason("mission", "ParamChange: not in force at the controller")
        time.sleep(1.5)
        assert system.imp.last(keys.impairment).drop_prob == 0.0
        assert not system.ctrl.last(keys.controller_status).stale
        st = system.status.last(keys.mission_status)
        assert st.mission_id == mission_id and "MANUAL" not in st.reason, st.reason
    finally:
        token.undeclare()


def test_replayed_duplicated_and_conflicting_poses_are_counted(system):
    """Every plant batch re-put byte for byte at once, with a copy 3 m off at the same stamps; then,
    with the plant frozen (SIGSTOP), its last batch again (duplicate), a copy of it 3 m off
    (conflict) and batches 2 s old (stale).

    An echo is a duplicate only if it arrives before the plant's next batch (10 ms at x2), which a
    busy machine's scheduler often decides otherwise (CI: 40 of 40 echoes arrived later, all
    counted stale). With the plant frozen nothing newer can come first; simulated time stands
    still meanwhile, and the plant forgives the stall, as after any pause of a busy machine."""
    bus, keys = system.bus, system.bus.keys
    old: list[bytes] = []
    last = {"payload": b"", "at": time.monotonic()}
    sent = [0]
    stop = threading.Event()

    def on_batch(sample) -> None:
        if stop.is_set():
            return
        payload = sample.payload.to_bytes()
        last["payload"], last["at"] = payload, time.monotonic()
        if sent[0] >= 40:
            return
        bus.session.put(keys.plant_poses, payload)
        batch = try_decode(PoseBatch, payload).msg
        bus.session.put(keys.plant_poses, encode(replace(batch, x_m=np.asarray(batch.x_m) + 3.0)))
        old.append(payload)
        sent[0] += 1

    def counted(reason: str) -> bool:
        return all(system.reasons(s).get(reason, 0) > 0 for s in ("controller", "mission"))

    sub = bus.session.declare_subscriber(keys.plant_poses, on_batch)
    plant = bus.procs["plant"]
    try:
        wait_for(lambda: sent[0] >= 40, 30, "40 plant batches echoed")
        time.sleep(2.0)
        plant.send_signal(signal.SIGSTOP)
        wait_for(lambda: time.monotonic() - last["at"] > 0.3, 10, "the frozen plant's last batch")
        stop.set()  # from here on, our own puts come back to this subscriber
        batch = try_decode(PoseBatch, last["payload"]).msg
        bus.session.put(keys.plant_poses, last["payload"])
        bus.session.put(keys.plant_poses, encode(replace(batch, x_m=np.asarray(batch.x_m) + 3.0)))
        for payload in old[:5]:
            bus.session.put(keys.plant_poses, payload)
        # Keep it frozen until the puts have surely arrived: health reports may lag (bounded).
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not (counted("PoseBatch: duplicate") and counted("PoseBatch: conflict")):
            time.sleep(0.02)
    finally:
        plant.send_signal(signal.SIGCONT)
        sub.undeclare()
    for service in ("controller", "mission"):
        for reason in ("PoseBatch: duplicate", "PoseBatch: conflict", "PoseBatch: stale"):
            system.wait_reason(service, reason)
    wait_for(lambda: not system.ctrl.last(keys.controller_status).stale, 30,
             "the vehicles free again after the plant was frozen")


def test_the_outcome_is_the_one_an_untouched_run_has(system):
    keys = system.bus.keys
    wait_for(lambda: (s := system.status.last(keys.mission_status)) is not None and s.state != "running",
             300, "the outcome")
    wait_for(lambda: system.outcome.last(keys.mission_outcome) is not None, 10, "the mission outcome")
    out = system.outcome.last(keys.mission_outcome)
    assert out.state == "succeeded", out.reason
    assert out.collisions == 0 and out.min_separation_m >= 2 * SCN.geometry.r_v
    assert out.arrival_radius_m == pytest.approx(scenario_arrival_radius_m(SCN))
    assert out.elapsed_s < 120, out.elapsed_s  # main: 1008 s after the forged clocks
    cs = system.ctrl.last(keys.controller_status)
    print("\n" + json.dumps({"elapsed_s": out.elapsed_s, "missed_ticks": cs.missed_ticks,
                             "controller": system.reasons("controller"), "mission": system.reasons("mission")},
                            indent=1))
