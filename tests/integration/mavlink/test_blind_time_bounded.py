"""Blind time bounded by default (issue 19, part 2): three GUIDED rovers (``lbcs mavsim``) over
UDP behind radio links that are cut for 5 s mid-mission. ``lbcs bridge`` with no GUID_TIMEOUT
option sets each rover's GUID_TIMEOUT to the mission's ``live.command_timeout_s`` (0.5 s),
confirmed by PARAM_VALUE and reported in LinkHealth, so each rover stops on its own within
about that of the cut (Rover's shipped 3 s drove them 2.4-2.6 m blind); on exit the bridge puts
back the 3 s it found. Real processes, real MAVLink over UDP, real Zenoh, wall time."""

from __future__ import annotations

import math
import time

import pytest

from interfaces import mavlink as mv
from interfaces.messages import LinkHealth, Pose
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, wait_for
from test_mavsim import connect, mavsim_process, wait_msg
from udp_cut import CuttableLink

pytestmark = pytest.mark.integration

MAV_SHORT = ROOT / "scenarios" / "mavlink_short.toml"
CUT_S = 5.0


@pytest.mark.timeout(150)
def test_a_cut_link_leaves_each_rover_blind_for_command_timeout_only(bus):
    scenario = load_scenario(MAV_SHORT)
    ids = scenario.vehicle_ids
    timeout_s = scenario.live.command_timeout_s
    poses, links = Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.link_all, LinkHealth, links)
    bus.spawn("mission", "mission", str(MAV_SHORT), *bus.args())
    poses_arg = "--poses=" + ";".join(f"{x!r},{y!r},{t!r}" for x, y, t in scenario.poses.tolist())
    with mavsim_process("--vehicles", str(scenario.n), poses_arg) as sim:
        radios = [CuttableLink(v["port"]) for v in sim["vehicles"]]
        try:
            vehicles = [f"{vid}={r.url}@{v['sysid']}" for vid, r, v in zip(ids, radios, sim["vehicles"])]
            bus.spawn("bridge", "bridge", *bus.args(), "--arm", *(a for v in vehicles for a in ("--vehicle", v)))
            wait_for(lambda: all((h := links.last(bus.keys.link(v))) is not None and h.armed and h.mode == "GUIDED"
                                 and h.guid_timeout_s == pytest.approx(timeout_s) for v in ids), 30,
                     "every vehicle GUIDED, armed, GUID_TIMEOUT confirmed in LinkHealth")
            assert bus.log("bridge").count(f"GUID_TIMEOUT = {timeout_s:g} s (confirmed by PARAM_VALUE)") == len(ids)
            bus.spawn("controller", "controller", *bus.args())
            wait_for(lambda: all((p := poses.last(bus.keys.plant_pose(v))) is not None and abs(p.v_m_s) > 0.3
                                 for v in ids), 30, "every vehicle driving")
            before = {v: poses.last(bus.keys.plant_pose(v)) for v in ids}
            for r in radios:
                r.cut.set()
            t_cut, t_cut_ns = time.monotonic(), time.time_ns()
            n_cut = len(poses.snapshot())
            time.sleep(CUT_S)  # the outage itself: the input of this test, not a wait for a result
            assert all(r.dropped > 0 for r in radios)
            for r in radios:
                r.cut.clear()
            wait_for(lambda: {m.vehicle_id for _, m, _ in poses.snapshot()[n_cut:]} == set(ids), 15,
                     "poses from every vehicle after the link is back")
            first_after: dict[str, Pose] = {}
            for _, m, _ in poses.snapshot()[n_cut:]:
                first_after.setdefault(m.vehicle_id, m)
            # the rover's speed lags its targets by at most 1 s at ATC_ACCEL_MAX (1 m/s/s): bound it
            # by the fastest target of the last 1.5 s before the cut. The vehicle centre moves at
            # hypot(v, eta w / 2) (model (3)); after GUID_TIMEOUT Rover stops at ATC_ACCEL_MAX
            # (v^2 / 2a) and unwinds the turn at ATC_STR_ACC_MAX (eta/2 w^2 / 2 alpha)
            recent = [m for _, m, rx in poses.snapshot()[:n_cut] if rx >= t_cut_ns - 1_500_000_000]
            half_eta, alpha = scenario.geometry.eta / 2, math.radians(120.0)
            report = []
            for v in ids:
                b, a = before[v], first_after[v]
                moved = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
                mine = [m for m in recent if m.vehicle_id == v]
                speed = max(abs(m.v_m_s) for m in mine)
                turn = max(abs(m.w_rad_s) for m in mine)
                # 'before' is the last pose heard before the cut: it was measured age_s before it, and
                # the rover drove on, not blind, meanwhile (a busy machine delivers it late)
                age_s = max(0.0, (t_cut_ns - b.stamp_ns) * 1e-9)
                centre_m_s = math.hypot(speed, half_eta * turn)
                bound = (centre_m_s * (age_s + timeout_s + 0.1) + speed ** 2 / 2.0
                         + half_eta * turn ** 2 / (2 * alpha) + 0.05)
                report.append(f"{v}: {moved:.2f} m at {speed:.2f} m/s, {turn:.2f} rad/s, last pose {age_s * 1e3:.0f} ms "
                              f"before the cut (bound {bound:.2f} m)")
                assert moved < bound, report[-1]
                # Rover's default 3 s: 2.4-2.6 m in the runs
                assert moved - centre_m_s * age_s < 1.2, report[-1]
            print(f"\n{CUT_S:.0f} s link cut at {time.monotonic() - t_cut:.1f} s ago; GUID_TIMEOUT "
                  f"{timeout_s:g} s by default; driven blind: " + "; ".join(report))
            assert bus.stop("controller") == 0
            # an orderly stop: zero targets, GUID_TIMEOUT back to what the rovers had, close
            assert bus.stop("bridge") == 0
            log = (bus.log_dir / "bridge.log").read_text(errors="replace")  # whole: the summaries are long
            assert log.count("GUID_TIMEOUT restored to 3 s (confirmed 3 s)") == len(ids), log[-3000:]
        finally:
            for r in radios:
                r.close()
        c = connect(sim["vehicles"][1]["client_url"], 2)
        mv.param_request_read(c, 2, "GUID_TIMEOUT")
        m = wait_msg(c, "PARAM_VALUE", 3.0, lambda m: m.param_id == "GUID_TIMEOUT")
        assert m is not None and m.param_value == pytest.approx(3.0)
        c.close()
