"""One plant API: the command rules' one owner, the factory signature, the Zenoh-free types, and
one driver loop for a backend that steps and one that runs in its own time (injected transport)."""

from __future__ import annotations

import threading
import time

import grimp
import numpy as np
import pytest

from interfaces.messages import Clock, CommandBatch, PoseBatch
from interfaces.scenario import load_scenario
from livebus import SHORT, FakeService, wait_for
from services.plant.api import (
    DRIVING, HOLDING, NO_COMMAND, TIMED_OUT, BackendOptions, CommandSet, PoseSample, Restorable, Steppable,
    make_backend, steps,
)
from services.plant.run import Driver, DriverOptions
from services.plant.swarm import SwarmBackend
from sim_plant.command_hold import CommandHold


def test_the_api_imports_nothing_from_zenoh_nor_the_services_core():
    """No chain of imports, direct or not, from the API (and the rules it names) to the bus."""
    graph = grimp.build_graph("services", "sim_plant", "interfaces", "lbcs_control", include_external_packages=True)
    for module in ("services.plant.api", "sim_plant.command_hold"):
        for bus in ("zenoh", "services.core", "services.plant.port"):
            chain = graph.find_shortest_chain(importer=module, imported=bus, as_packages=True)
            assert chain is None, f"{module} imports {bus}: {' -> '.join(chain or ())}"


def test_command_hold_newer_than_clamp_timeout_and_hold():
    # max_age_ns: these stamps are in another clock than the receipts (see the too-old test)
    hold = CommandHold(3, v_max_m_s=1.0, w_max_rad_s=2.0, timeout_ns=500, max_age_ns=10**9)
    assert hold.in_force(0)[2].tolist() == [NO_COMMAND] * 3
    clamped = hold.take(np.array([0, 2]), np.array([5.0, 0.5]), np.array([0.0, -9.0]), np.array([False, True]), 10, 100)
    assert clamped.tolist() == [True, True] and hold.clamped == 2
    v, w, state = hold.in_force(600)  # received at 100: in force until 600 inclusive
    assert state.tolist() == [DRIVING, NO_COMMAND, HOLDING] and v.tolist() == [1.0, 0.0, 0.0] and w[0] == 0.0
    assert hold.in_force(601)[2].tolist() == [TIMED_OUT, NO_COMMAND, TIMED_OUT]
    assert hold.take_one(0, 0.1, 0.0, False, 9, 700) is None  # older than the one held: ignored
    assert hold.take_one(0, 0.1, 0.0, False, 10, 700) is False  # same stamp: taken (a batch's twin)
    assert hold.in_force(700)[0][0] == 0.1 and hold.rx_ns[0] == 700
    late = hold.take(np.array([0, 1]), np.array([0.2, 0.3]), np.zeros(2), np.zeros(2, bool), 5, 800)
    assert late.tolist() == [False, False] and hold.stamp_ns.tolist() == [10, 5, 10]
    with pytest.raises(ValueError, match="timeout_ns"):
        CommandHold(1, v_max_m_s=1.0, w_max_rad_s=1.0, timeout_ns=0)
    with pytest.raises(ValueError, match="max_age_ns"):
        CommandHold(1, v_max_m_s=1.0, w_max_rad_s=1.0, timeout_ns=500, max_age_ns=-1)


def test_a_command_older_than_max_age_on_arrival_is_not_taken_but_a_hold_is():
    hold = CommandHold(2, v_max_m_s=1.0, w_max_rad_s=2.0, timeout_ns=500)  # max age: the timeout
    assert not hold.too_old(1000, 1500) and hold.too_old(1000, 1501)
    assert hold.take_one(0, 0.5, 0.0, False, 1000, 1501) is None and hold.stamp_ns[0] == -1
    assert hold.take_one(0, 0.5, 0.0, False, 1000, 1500) is False and hold.in_force(1500)[0][0] == 0.5
    # a batch 2 s old: the moving command is not taken, the hold is (stopping is always believed)
    hold.take(np.array([0, 1]), np.array([0.9, 0.0]), np.zeros(2), np.array([False, True]), 2000, 4000)
    assert hold.stamp_ns.tolist() == [1000, 2000] and hold.in_force(4000)[2].tolist() == [TIMED_OUT, HOLDING]


def test_a_command_is_fresh_only_within_max_age_of_its_stamp_a_hold_always():
    """The safety layer's deadline (max_age_ns, its lag) shorter than the timeout: a command past
    it is not taken, one taken is in force until the timeout but fresh (may be re-sent to a rover
    that keeps a target on its own) only until its stamp + max age."""
    hold = CommandHold(2, v_max_m_s=1.0, w_max_rad_s=2.0, timeout_ns=500, max_age_ns=100)
    assert hold.take_one(0, 0.5, 0.0, False, 1000, 1101) is None  # 101 old: past the deadline
    assert hold.take_one(0, 0.5, 0.0, False, 1000, 1040) is False
    assert hold.take_one(1, 0.0, 0.0, True, 1000, 1900) is False  # a hold: always believed
    assert hold.fresh(1100).tolist() == [True, True] and hold.fresh(1101).tolist() == [False, True]
    v, _, state = hold.in_force(1540)
    assert state.tolist() == [DRIVING, HOLDING] and v[0] == 0.5  # in force until rx + timeout
    assert hold.in_force(1541)[2][0] == TIMED_OUT
    assert not CommandHold(1, v_max_m_s=1.0, w_max_rad_s=1.0, timeout_ns=500).fresh(0)[0]  # none yet


def test_scalar_and_array_paths_agree():
    rng = np.random.default_rng(3)
    a = CommandHold(4, v_max_m_s=1.0, w_max_rad_s=1.0, timeout_ns=50)
    b = CommandHold(4, v_max_m_s=1.0, w_max_rad_s=1.0, timeout_ns=50)
    for t in range(200):
        j = rng.choice(4, size=2, replace=False)
        v, w, h, stamp = rng.normal(0, 1.5, 2), rng.normal(0, 1.5, 2), rng.random(2) < 0.2, int(rng.integers(0, t + 1))
        a.take(j, v, w, h, stamp, t)
        for k in range(2):
            b.take_one(int(j[k]), float(v[k]), float(w[k]), bool(h[k]), stamp, t)
        for x, y in zip(a.in_force(t + 10), b.in_force(t + 10)):
            assert np.array_equal(x, y)
    assert a.clamped == b.clamped > 0


def test_one_factory_signature_with_the_options_optional():
    scenario, ids = object(), ("a",)
    seen = []

    class Two:
        def __init__(self, scenario, ids):
            seen.append(("two", ids))

    def three(scenario, ids, options):
        seen.append(("three", options.settings["port"]))

    make_backend(Two, scenario, ids, BackendOptions())
    make_backend(three, scenario, ids, BackendOptions(settings={"port": "/dev/ttyUSB0"}))
    assert seen == [("two", ids), ("three", "/dev/ttyUSB0")]


def test_the_swarm_is_a_backend_like_any_other_that_steps_and_restores():
    scenario = load_scenario(SHORT)
    ids = scenario.vehicle_ids[1:3]
    swarm = SwarmBackend(scenario, ids)
    assert isinstance(swarm, Steppable) and isinstance(swarm, Restorable) and steps(SwarmBackend)
    assert swarm.sample(0.0) is None  # no clock yet
    swarm.advance_to(1_000)
    first = swarm.sample(0.0)
    assert first.stamp_ns.tolist() == [1_000, 1_000] and np.allclose(first.x_m, scenario.poses[1:3, 0])
    swarm.apply(CommandSet(np.array([1.0, 0.0]), np.zeros(2), np.full(2, DRIVING, np.int8)))
    swarm.advance_to(1_000 + 500_000_000)
    moved = swarm.sample(0.0)
    assert moved.x_m[0] - first.x_m[0] == pytest.approx(0.5 * np.cos(first.theta_rad[0]), rel=1e-6)
    assert moved.x_m[1] == first.x_m[1] and moved.v_m_s.tolist() == [1.0, 0.0]
    swarm.restore(PoseSample(np.array([1]), np.array([0]), np.array([7.0]), np.array([8.0]), np.array([0.5]),
                             np.zeros(1), np.zeros(1)))
    assert swarm.sample(0.0).x_m[1] == 7.0 and swarm.sample(0.0).y_m[1] == 8.0


def _drive(driver: Driver, svc: FakeService, until) -> None:
    thread = threading.Thread(target=driver.run, daemon=True)
    thread.start()
    try:
        wait_for(lambda: until() or not thread.is_alive(), 30, "the driver's progress")
    finally:
        svc.stop.set()
        thread.join(10)
    assert not thread.is_alive()


def test_the_driver_owns_the_clock_of_a_stepping_backend():
    """Simulated time flat out (no controller sending: no tick waits), poses on the pose grid,
    a Clock at every pose and every controller tick (not at each physics step), a silenced
    vehicle's poses withheld from its time on."""
    scenario = load_scenario(SHORT)
    svc = FakeService()
    backend = SwarmBackend(scenario, scenario.vehicle_ids)
    driver = Driver(svc, scenario, backend, DriverOptions(sim_time=True, speedup=0.0, silence=((0, 0.5),)))
    clocks = lambda: [m for _, m in svc.sent if isinstance(m, Clock)]  # noqa: E731
    _drive(driver, svc, lambda: driver.sim_ns >= 1_000_000_000)
    stamps = [c.stamp_ns for c in clocks()]
    pose_ns, tick_ns = 20_000_000, 50_000_000  # the scenario's 50 Hz poses, 20 Hz controller
    assert stamps[:4] == [0, 20_000_000, 40_000_000, 50_000_000] and stamps == sorted(stamps)
    assert all(t % pose_ns == 0 or t % tick_ns == 0 for t in stamps)
    assert {t for t in range(0, 1_000_000_000, 10_000_000) if t % pose_ns == 0 or t % tick_ns == 0} <= set(stamps)
    batches = [m for _, m in svc.sent if isinstance(m, PoseBatch)]
    assert all(b.stamp_ns % 20_000_000 == 0 for b in batches) and len(batches) >= 50
    assert all(scenario.vehicle_ids[0] in b.vehicle_ids for b in batches if b.stamp_ns < 500_000_000)
    assert all(scenario.vehicle_ids[0] not in b.vehicle_ids for b in batches if b.stamp_ns >= 500_000_000)
    assert svc.clock.now_ns() == driver.sim_ns  # the service's clock is the driver's


def test_the_driver_applies_commands_to_a_real_time_backend_and_survives_its_faults():
    scenario = load_scenario(SHORT)
    ids = scenario.vehicle_ids[:2]

    class Flaky:
        def __init__(self):
            self.ids, self.calls, self.applied = ids, 0, []

        def apply(self, commands):
            self.applied.append(commands)

        def sample(self, timeout_s):
            self.calls += 1
            if self.calls % 3 == 0:
                raise OSError("serial port hiccup")
            return PoseSample.of_all(self.calls, scenario.poses[:2].copy(), np.zeros(2), np.zeros(2))

        def close(self):
            pass

    svc, backend = FakeService(), Flaky()
    with pytest.raises(ValueError, match="need a backend that steps"):
        Driver(svc, scenario, backend, DriverOptions(sim_time=True))
    driver = Driver(svc, scenario, backend, DriverOptions())
    n = 2
    batch = CommandBatch(seq=0, stamp_ns=time.time_ns(), tick=0, vehicle_ids=ids, v_m_s=np.array([0.5, 9.0]),
                         w_rad_s=np.zeros(n), vx_m_s=np.zeros(n), vy_m_s=np.zeros(n), pose_seq=np.full(n, -1),
                         pose_stamp_ns=np.full(n, -1), hold=np.zeros(n, dtype=bool))
    svc.handlers[svc.keys.commands](batch, svc.keys.commands, 0)
    _drive(driver, svc, lambda: driver.failures >= 3)
    driving = [c for c in backend.applied if c.state.tolist() == [DRIVING, DRIVING]]
    assert driving and driving[-1].v_m_s.tolist() == [0.5, scenario.geometry.v_max]  # clamped by the port
    assert driver.failures >= 3 and "backend failures=" in svc.detail
    assert sum(isinstance(m, PoseBatch) for _, m in svc.sent) >= 4  # it kept its loop
