"""``lbcs rerun`` re-runs the safety layer when the recorded controller ran it: a small recording
written with interfaces.recording by the live controller's own tick steps (the law, the output
check and the layer of sim_plant.live_tick, an ideal plant stepping (3) between ticks), with the
law's pair avoidance off (beta = 0) so that the layer changes commands. No process, no network."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from interfaces.codec import encode
from interfaces.keys import Keys
from interfaces.messages import Command, ControllerStatus, LinkHealth, Mission, Pose
from interfaces.recording import McapRecorder
from interfaces.scenario import load_scenario, scenario_from_dict, scenario_to_dict
from livebus import ROOT
from services.tools import rerun
from sim_plant.from_scenario import make_controller
from sim_plant.kinematics import vehicle_step
from sim_plant.live_tick import (
    layer_ages_s, live_safety_filter, pose_ages_ns, sanitise, with_layer_commands,
)

PREFIX = "lbcs/rerun_test"
T0_NS = 1_000_000_000_000
TICKS = 120


def _scenario():
    """short_mission with beta = 0 and two vehicles 3 m apart converging on the landmark."""
    data = scenario_to_dict(load_scenario(ROOT / "scenarios" / "short_mission.toml"))
    data["controller"]["beta"] = 0.0
    data["vehicles"] = {"n": 2, "ids": ["ugv0", "ugv1"], "poses": [[0.0, 0.0, 0.6], [0.0, 3.0, -0.6]]}
    data["landmarks"] = [{"x": 12.0, "y": 1.5, "r": 1.0}]
    return scenario_from_dict(data)


def write_recording(path: Path, *, layer_on: bool, guid_timeout_s: float | None = None,
                    link_lag_s: float | None = None, report_lag: bool = True) -> dict:
    """A live run as the controller computes it, recorded; returns what the 'live' layer did."""
    scenario = _scenario()
    ids, g = scenario.vehicle_ids, scenario.geometry
    keys = Keys(PREFIX)
    rate = scenario.live.controller_rate_hz
    period_ns = round(1e9 / rate)
    ctrl = make_controller(scenario)
    layer = live_safety_filter(scenario, rate_hz=rate, pose_timeout_s=scenario.live.pose_timeout_s) \
        if layer_on else None
    state = scenario.poses.copy()
    v_app = np.zeros(len(ids))
    w_app = np.zeros(len(ids))
    mission = Mission(seq=0, stamp_ns=T0_NS, mission_id="m-rerun", scenario=scenario_to_dict(scenario))
    changed = 0
    with_rec = McapRecorder(path, prefix=PREFIX, foxglove=False)
    try:
        with_rec.write(keys.mission, encode(mission), T0_NS)
        k0 = T0_NS // period_ns + 1
        for j in range(TICKS):
            k = k0 + j
            now_ns = k * period_ns
            pose_ns = now_ns - 30_000_000   # poses 30 ms old at the tick
            stamps = np.full(len(ids), pose_ns, dtype=np.int64)
            for i, vid in enumerate(ids):
                pose = Pose(vehicle_id=vid, seq=j, stamp_ns=pose_ns, x_m=float(state[i, 0]),
                            y_m=float(state[i, 1]), theta_rad=float(state[i, 2]),
                            v_m_s=float(v_app[i]), w_rad_s=float(w_app[i]))
                with_rec.write(keys.plant_pose(vid), encode(pose), pose_ns + 1_000_000)
            if guid_timeout_s is not None and j == 40:
                link = LinkHealth(seq=0, stamp_ns=now_ns, vehicle_id="ugv1", connected=True, heartbeat_age_s=0.1,
                                  mode="GUIDED", armed=True, system_id=2, guid_timeout_s=guid_timeout_s,
                                  pose_time="timesync", timesync_rtt_s=0.001, reboots=0,
                                  rearm_after_reboot=False)
                with_rec.write(keys.link("ugv1"), encode(link), now_ns - 2_000_000)
                layer.limits = replace(layer.limits, blind_s=guid_timeout_s)
            if link_lag_s is not None and j == 40:  # as the controller learns a rover link's delay
                layer.limits = replace(layer.limits, lag_s=scenario.safety.lag_s + link_lag_s)
            tick_lag_s = layer.limits.lag_s if layer is not None and report_lag else -1.0
            xy, theta = state[:, :2].copy(), state[:, 2].copy()
            res, _ = sanitise(ctrl.tick((now_ns - T0_NS) * 1e-9, xy, theta, np.ones(len(ids), bool)),
                              g.v_max, g.w_max)
            safe = None
            if layer is not None:
                safe = layer.apply(now_ns * 1e-9, xy, theta, res.v, res.w, res.hold, v_app, w_app,
                                   layer_ages_s(pose_ages_ns(stamps, now_ns)))
                res = with_layer_commands(res, safe, theta, g.eta)
                changed += int(safe.intervened.sum())
            for i, vid in enumerate(ids):
                cmd = Command(vehicle_id=vid, seq=j, stamp_ns=now_ns, v_m_s=float(res.v[i]),
                              w_rad_s=float(res.w[i]), vx_m_s=float(res.velocity[i, 0]),
                              vy_m_s=float(res.velocity[i, 1]), pose_seq=j, pose_stamp_ns=pose_ns, tick=k,
                              hold=bool(res.hold[i]))
                with_rec.write(keys.command(vid), encode(cmd), now_ns + 500_000)
            status = ControllerStatus(
                seq=j, stamp_ns=now_ns, tick=k, subsystem=res.p, n_subsystems=ctrl.params.n_subsystems,
                lyapunov=(), centroid_x_m=0.0, centroid_y_m=0.0, distance_to_target_m=1.0, lateness_ns=0,
                compute_ns=1, missed_ticks=0, pose_age_ns=(30_000_000,) * len(ids), stale=(),
                switch_times_s=(), stalled=False, converged=False, rejected=0, mission_id=mission.mission_id,
                safety_filter=layer_on,
                safety_modified=tuple(ids[i] for i in np.flatnonzero(safe.modified)) if safe else (),
                safety_braking=tuple(ids[i] for i in np.flatnonzero(safe.braking)) if safe else (),
                interventions=tuple(layer.interventions.tolist()) if layer else (), safety_lag_s=tick_lag_s)
            with_rec.write(keys.controller_status, encode(status), now_ns + 600_000)
            # the plant: the command acts at once (ideal actuators) until the next tick
            for _ in range(5):
                state, v_app, w_app = vehicle_step(state, res.v, res.w, g.eta, 1.0 / (5 * rate))
    finally:
        with_rec.close()
    return {"interventions": None if layer is None else layer.interventions.tolist(), "changed": changed}


def _rerun(path: Path, *extra: str, json_out: Path | None = None) -> tuple[int, dict]:
    parser = argparse.ArgumentParser()
    rerun.add_arguments(parser)
    out = json_out or path.with_suffix(".json")
    args = parser.parse_args([str(path), "--json", str(out), *extra])
    code = rerun.run(args)
    return code, json.loads(out.read_text())


@pytest.fixture(scope="module")
def layered(tmp_path_factory):
    path = tmp_path_factory.mktemp("rerun") / "layer_on.mcap"
    live = write_recording(path, layer_on=True)
    assert live["changed"] > 10, "the recording must hold interventions to be a test"
    return path, live


def test_a_recording_with_the_layer_on_is_rerun_through_it_identically(layered, capsys):
    path, live = layered
    code, rep = _rerun(path)
    out = capsys.readouterr().out
    assert code == rerun.EXIT_OK and rep["identical"], out
    assert rep["safety_filter"] == "on" and rep["safety_filter_recorded"] == "on"
    assert rep["safety_filter_source"].startswith("as recorded")
    per = rep["safety"]["interventions"]
    assert [per[v]["rerun"] for v in ("ugv0", "ugv1")] == live["interventions"]
    assert all(c["recorded"] == c["rerun"] for c in per.values())
    assert rep["safety"]["interventions_rerun"] == live["changed"] and rep["safety"]["ticks_interventions_differ"] == 0
    assert "safety layer ON, as recorded" in out and f"recorded / re-run: {live['changed']} / {live['changed']}" in out


def test_the_pure_law_leaves_out_what_the_layer_changed(layered, capsys):
    """--safety-filter off re-runs the law: the commands the layer changed live (its recorded
    statuses name them) are counted, not compared; every other command is the law's."""
    path, live = layered
    code, rep = _rerun(path, "--safety-filter", "off")
    out = capsys.readouterr().out
    assert code == rerun.EXIT_OK and rep["identical"], out
    assert rep["safety_filter"] == "off" and rep["safety_filter_recorded"] == "on"
    assert "safety layer OFF (the pure law), --safety-filter off (the recording says on)" in out
    assert rep["safety_changed_commands"] == live["changed"] == rep["safety"]["interventions_recorded"]
    assert rep["commands_compared"] == rep["ticks"] * 2 - live["changed"]
    assert rep["safety"]["interventions_rerun"] == 0
    # without the statuses' names, the law differs from the first tick the layer changed
    from services.tools.rerun_safety import recorded_safety
    statuses: list = []
    mission, imps, poses, cmds, _ = rerun.load_inputs(path, None, statuses=statuses)
    plain = rerun.compare(mission, imps, poses, cmds, form=None, sets=[], safety="off", safety_changed={})
    assert not plain["identical"]
    assert plain["first_divergence"]["tick"] == min(recorded_safety(statuses, mission.mission_id).changed)


def test_a_recording_without_the_layer_is_rerun_as_the_pure_law(tmp_path, capsys):
    path = tmp_path / "layer_off.mcap"
    write_recording(path, layer_on=False)
    code, rep = _rerun(path)
    assert code == rerun.EXIT_OK and rep["safety_filter"] == "off", capsys.readouterr().out
    assert rep["safety_filter_source"].startswith("as recorded")
    # through the layer it would not be what ran: it changes commands the law sent
    code, rep = _rerun(path, "--safety-filter", "on")
    assert code == rerun.EXIT_FAILED and rep["safety"]["interventions_rerun"] > 0
    assert rep["safety"]["interventions_recorded"] == 0 and rep["safety"]["first_intervention_difference"]


def test_a_longer_guid_timeout_reported_by_a_bridge_raises_the_blind_time_as_live(tmp_path, capsys):
    path = tmp_path / "guid.mcap"
    write_recording(path, layer_on=True, guid_timeout_s=2.0)
    code, rep = _rerun(path)
    assert code == rerun.EXIT_OK, capsys.readouterr().out
    assert rep["safety"]["blind_time_raised"] and rep["safety"]["blind_time_raised"][0].startswith("2 s (ugv1)@")
    assert rep["safety"]["limits"]["blind_s"] == pytest.approx(0.5)   # what it started with


def test_the_lag_a_recorded_tick_assumed_is_the_lag_its_rerun_assumes(tmp_path, capsys):
    """Live, the controller adds a rover link's delay to the layer's lag from receipt times a
    recording does not hold; ControllerStatus.safety_lag_s (v3) carries it, and the re-run
    follows it. Without it (a v2 status: -1) the same run's re-run would not agree."""
    path = tmp_path / "lag.mcap"
    live = write_recording(path, layer_on=True, link_lag_s=0.4)
    code, rep = _rerun(path)
    assert code == rerun.EXIT_OK, capsys.readouterr().out
    assert rep["safety"]["ticks_interventions_differ"] == 0
    assert rep["safety"]["interventions_rerun"] == live["changed"]
    assert rep["safety"]["lag_as_recorded"][0].startswith("0.5 s@")
    unreported = tmp_path / "lag_v2.mcap"
    write_recording(unreported, layer_on=True, link_lag_s=0.4, report_lag=False)
    _, rep = _rerun(unreported)
    assert rep["safety"]["ticks_interventions_differ"] > 0 and not rep["safety"]["lag_as_recorded"]
