"""lbcs rerun / plot / report on real recordings: live (synthetic), cut, damaged, exported.

The live recording is computed in-process with ``make_controller`` and written with the real
recorder class; every command runs as a real ``lbcs`` process.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from test_recorder import PREFIX, ROOT, T0, free_port, lbcs

# No file-wide 120 s bound: a test here builds a simulated and a synthetic live recording and then
# runs two or three lbcs processes; beside 3 busy loops that came to 120 s once (38 s is typical).
# The suite's 300 s applies.


# ----------------------------------------------------------------------------------------------
# Rerun: a synthetic live recording computed in-process with make_controller


def synthetic_live_recording(path: Path, ticks: int = 160, xi: float = 0.3, xi_seed: int = 7,
                             pose_log_delay_ns: int = 0, chunk_size: int = 256 * 1024) -> None:
    """What a live run records: Mission, Impairment, impaired poses (vehicle/*/pose) at 50 Hz,
    true poses (plant/*/pose), Commands and ControllerStatus at 20 Hz, plus stop-time holds.
    Messages are written in receive (log time) order; ``pose_log_delay_ns`` makes the recorder
    receive the poses that late (after the commands computed from them). The plant poses say
    v = w = 0 (a plant that applies nothing) while the commands move."""
    from interfaces.codec import encode
    from interfaces.keys import Keys
    from interfaces.recording import McapRecorder
    from interfaces.messages import Command, ControllerStatus, Impairment, Mission, Pose
    from interfaces.scenario import load_scenario, scenario_to_dict
    from sim_plant.from_scenario import make_command_hold, make_controller, make_plant

    k = Keys(PREFIX)
    sc = load_scenario(ROOT / "scenarios" / "short_mission.toml")
    ids = sc.vehicle_ids
    ctrl = make_controller(sc)
    plant, hold = make_plant(sc), make_command_hold(sc)
    rng = np.random.default_rng(11)
    tick_ns, pose_ns, phys_ns = 50_000_000, 20_000_000, 10_000_000
    base_tick = T0 // tick_ns + 1
    t_mission = base_tick * tick_ns - 30_000_000
    items: list[tuple[int, int, str, bytes]] = []

    class _Sorted:  # collects (log time, order) and writes in log-time order at the end
        def write(self, key: str, payload: bytes, t: int) -> None:
            items.append((t, len(items), key, payload))

    rec = _Sorted()
    if True:
        rec.write(k.mission, encode(Mission(0, t_mission, "live-1", scenario_to_dict(sc))), t_mission)
        rec.write(k.impairment, encode(Impairment(0, t_mission, xi, xi_seed, 0.01, 0.0, 0.0, 0.0, 0.0, 1)),
                  t_mission + 1000)
        ctrl.set_noise(xi, xi_seed)  # the controller reacts to the Impairment message
        latest = [None] * len(ids)
        pseq = [0] * len(ids)
        t_ns = t_mission
        while t_ns < (base_tick + ticks) * tick_ns:
            if t_ns % pose_ns == 0:
                for i, vid in enumerate(ids):
                    x, y, th = plant.state[i]
                    true = Pose(vid, pseq[i], t_ns, float(x), float(y), float(th), 0.0, 0.0)
                    seen = Pose(vid, pseq[i], t_ns, float(x + rng.normal(0, 0.01)), float(y + rng.normal(0, 0.01)),
                                float(th), 0.0, 0.0)
                    pseq[i] += 1
                    rec.write(k.plant_pose(vid), encode(true), t_ns + 100_000 + pose_log_delay_ns)
                    rec.write(k.pose(vid), encode(seen), t_ns + 300_000 + pose_log_delay_ns)
                    latest[i] = seen
            if t_ns % tick_ns == 0 and t_ns >= base_tick * tick_ns:
                tick = t_ns // tick_ns
                xy = np.array([[p.x_m, p.y_m] if p else [math.nan, math.nan] for p in latest])
                th = np.array([p.theta_rad if p else math.nan for p in latest])
                fresh = np.array([p is not None and t_ns - p.stamp_ns <= 500_000_000 for p in latest])
                res = ctrl.tick(max(t_ns - t_mission, 0) * 1e-9, xy, th, fresh)
                for i, vid in enumerate(ids):
                    p = latest[i]
                    rec.write(k.command(vid), encode(Command(
                        vid, tick - base_tick, t_ns, float(res.v[i]), float(res.w[i]), float(res.velocity[i, 0]),
                        float(res.velocity[i, 1]), p.seq if p else -1, p.stamp_ns if p else -1, tick,
                        bool(res.hold[i]))), t_ns + 1_000_000)
                hold.take(np.arange(len(ids)), res.v, res.w, np.zeros(len(ids), bool), t_ns, t_ns)
                lyap = tuple(float(a) for a in res.lyapunov) if np.all(np.isfinite(res.lyapunov)) else ()
                rec.write(k.controller_status, encode(ControllerStatus(
                    tick - base_tick, t_ns, tick, res.p, ctrl.params.n_subsystems, lyap, float(res.centroid[0]),
                    float(res.centroid[1]), res.distance_to_target_m, 0, 1000, 0, tuple(0 for _ in ids), (),
                    tuple(ctrl.switching.switch_times), res.stalled, res.converged, 0, "live-1")), t_ns + 1_100_000)
            plant.set(*hold.in_force(t_ns)[:2])
            plant.step(phys_ns * 1e-9)
            t_ns += phys_ns
        for vid in ids:  # the controller's stop-time holds
            rec.write(k.command(vid), encode(Command(vid, 10**6, t_ns + 7, 0.0, 0.0, 0.0, 0.0, -1, -1, ticks, True)),
                      t_ns + 2_000_000)
    with McapRecorder(path, scenario=scenario_to_dict(sc), chunk_size=chunk_size) as out:
        for t, _, key, payload in sorted(items):
            out.write(key, payload, t)


@pytest.fixture(scope="module")
def live_recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("live") / "live.mcap"
    synthetic_live_recording(path)
    return path


def test_rerun_identical_for_unchanged_controller(live_recording: Path) -> None:
    r = subprocess.run(lbcs("rerun", str(live_recording)), cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "IDENTICAL" in r.stdout and "160 ticks x 4 vehicles" in r.stdout


def test_rerun_detects_changed_parameter(live_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "cmp.json"
    r = subprocess.run(lbcs("rerun", str(live_recording), "--set", "controller.beta=12", "--json", str(out)),
                       cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "DIVERGED" in r.stdout and "first divergence: tick" in r.stdout
    rep = json.loads(out.read_text())
    assert rep["identical"] is False and rep["first_divergence"]["vehicle"] in ("ugv0", "ugv1", "ugv2", "ugv3")
    assert rep["max_abs_diff_v"] > 1e-9


def test_rerun_noise_seed_matters(live_recording: Path) -> None:
    from services.tools.rerun import compare, load_inputs

    mission, imps, poses, cmds, _ = load_inputs(live_recording, None)
    assert compare(mission, imps, poses, cmds, form=None, sets=[])["identical"]
    assert not compare(mission, [], poses, cmds, form=None, sets=[])["identical"]  # no xi: differs


def test_rerun_bad_input(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"garbage")
    r = subprocess.run(lbcs("rerun", str(bad)), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    from interfaces.recording import McapRecorder

    empty = tmp_path / "empty.mcap"
    McapRecorder(empty).close()
    r = subprocess.run(lbcs("rerun", str(empty)), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no Mission" in r.stderr


# ----------------------------------------------------------------------------------------------
# Plot / report


SUMMARY_KEYS = {
    "scenario", "form", "switching", "xi", "n", "converged", "t_converged", "stop_reason", "stalled",
    "final_subsystem", "final_centroid_error", "min_separation", "protective_radius", "collision_free",
    "min_obstacle_clearance", "landmark_closest_approach", "target_closest_approach", "switch_times",
    "switch_reasons", "lyapunov_monotone", "lyapunov_violations", "lyapunov_max_rel_increase", "max_speed",
    "max_turn_rate", "turn_rate_bound", "max_steering_angle", "phi_max", "steering_limit_exceeded_fraction",
    "t_end", "steps", "wall_time_s",
}


RECORDING_KEYS = {"applied_speeds", "controller_timing", "partial", "recording_starts_s"}  # what only a recording has


@pytest.fixture(scope="module")
def sim_recording(tmp_path_factory):
    from interfaces.scenario import load_scenario
    from services.tools.sim_export import write_sim_mcap
    from sim_plant.simulate import simulate

    result = simulate(load_scenario(ROOT / "scenarios" / "short_mission.toml"))
    path = tmp_path_factory.mktemp("sim") / "sim.mcap"
    write_sim_mcap(result, path, start_ns=T0)
    return path, result


def test_report_from_sim_mcap_matches_sim_summary(sim_recording, tmp_path: Path) -> None:
    path, result = sim_recording
    out = tmp_path / "report.json"
    r = subprocess.run(lbcs("report", str(path), "--json", str(out)), cwd=ROOT, capture_output=True,
                       text=True, timeout=90)
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(out.read_text())
    assert set(rep) == set(result.summary) | RECORDING_KEYS and SUMMARY_KEYS <= set(rep)
    s = result.summary
    assert rep["converged"] and abs(rep["t_converged"] - s["t_converged"]) < 1e-6
    assert rep["switch_times"] == pytest.approx(s["switch_times"]) and rep["switch_reasons"] == s["switch_reasons"]
    assert rep["final_subsystem"] == s["final_subsystem"]
    assert abs(rep["final_centroid_error"] - s["final_centroid_error"]) < 1e-9
    # sampled every log_every steps instead of every step: close, not equal
    assert abs(rep["min_separation"] - s["min_separation"]) < 0.05
    assert rep["max_speed"] <= s["max_speed"] + 1e-12 and rep["max_speed"] > 0.9 * s["max_speed"]


def test_plot_from_sim_and_live_mcap(sim_recording, live_recording: Path, tmp_path: Path) -> None:
    for src, name in ((sim_recording[0], "sim"), (live_recording, "live")):
        out = tmp_path / name
        r = subprocess.run(lbcs("plot", str(src), "--out", str(out)), cwd=ROOT, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        for png in ("trajectory.png", "lyapunov.png", "speeds.png"):
            data = (out / png).read_bytes()
            assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_report_from_live_mcap(live_recording: Path, sim_recording, tmp_path: Path) -> None:
    out = tmp_path / "live.json"
    r = subprocess.run(lbcs("report", str(live_recording), "--json", str(out), "--quiet"), cwd=ROOT,
                       capture_output=True, text=True, timeout=90)
    assert r.returncode == 1, r.stdout + r.stderr  # 8 s of a 75 s mission: not converged
    rep = json.loads(out.read_text())
    assert set(rep) == set(sim_recording[1].summary) | RECORDING_KEYS  # the keys of lbcs sim --json + 2
    assert rep["n"] == 4 and rep["steps"] == 160 and rep["xi"] == pytest.approx(0.3)
    assert rep["stop_reason"] == "end of recording" and rep["collision_free"]


# ----------------------------------------------------------------------------------------------
# Cut, damaged and exported recordings; applied speeds


def _corrupt_middle_chunk(src: Path, dst: Path) -> None:
    from mcap.reader import make_reader

    with open(src, "rb") as f:
        cis = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(cis) >= 4, len(cis)
    ci = cis[len(cis) // 2]
    data = bytearray(src.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid: mid + 32] = bytes(32)
    dst.write_bytes(bytes(data))


def test_rerun_refuses_an_offline_export_at_once(sim_recording) -> None:
    r = subprocess.run(lbcs("rerun", str(sim_recording[0])), cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "offline simulation export" in r.stderr and "live recordings" in r.stderr
    assert "DIVERGED" not in r.stdout and "Traceback" not in r.stderr


def test_rerun_on_a_cut_file_checks_the_ticks_whose_poses_are_present(tmp_path: Path) -> None:
    from interfaces.recording import is_finished, read_messages

    full = tmp_path / "late.mcap"
    # poses reach the recorder 120 ms late: the last commands of a cut file lack their poses
    synthetic_live_recording(full, pose_log_delay_ns=120_000_000, chunk_size=16 * 1024)
    whole = subprocess.run(lbcs("rerun", str(full)), cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert whole.returncode == 0 and "IDENTICAL" in whole.stdout and "PARTIAL" not in whole.stdout, whole.stdout
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    assert not is_finished(cut)
    out = tmp_path / "cut.json"
    r = subprocess.run(lbcs("rerun", str(cut), "--json", str(out)), cwd=ROOT, capture_output=True, text=True,
                       timeout=90)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "IDENTICAL" in r.stdout and "PARTIAL" in r.stdout and "is not in the recording" in r.stdout
    assert "truncated or was not finished" in r.stderr
    rep = json.loads(out.read_text())
    assert 40 < rep["ticks"] < rep["ticks_recorded"] <= 160, rep
    assert rep["stopped_early"]["tick"] > 0 and rep["recording_damage"]
    # the same cut, with a changed parameter: still detected on the ticks that are there
    r = subprocess.run(lbcs("rerun", str(cut), "--set", "controller.beta=12"), cwd=ROOT, capture_output=True,
                       text=True, timeout=90)
    assert r.returncode == 1 and "DIVERGED" in r.stdout, r.stdout + r.stderr
    with pytest.warns(UserWarning):
        assert len(list(read_messages(cut))) > 0


def test_damaged_recording_is_read_by_report_plot_replay_rerun(tmp_path: Path) -> None:
    full = tmp_path / "live.mcap"
    synthetic_live_recording(full, chunk_size=16 * 1024)
    bad = tmp_path / "bad.mcap"
    _corrupt_middle_chunk(full, bad)
    out = tmp_path / "rep.json"
    r = subprocess.run(lbcs("report", str(bad), "--json", str(out), "--quiet"), cwd=ROOT, capture_output=True,
                       text=True, timeout=90)
    assert r.returncode == 1, r.stdout + r.stderr  # read (not refused): not converged, as the whole file
    assert "1 of" in r.stderr and "chunks damaged" in r.stderr and "messages lost" in r.stderr
    rep = json.loads(out.read_text())
    assert 100 < rep["steps"] < 160
    r = subprocess.run(lbcs("plot", str(bad), "--out", str(tmp_path / "fig")), cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "chunks damaged" in r.stderr, r.stdout + r.stderr
    assert (tmp_path / "fig" / "speeds.png").stat().st_size > 5000
    r = subprocess.run(lbcs("rerun", str(bad)), cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert r.returncode == 0 and "PARTIAL" in r.stdout and "IDENTICAL" in r.stdout, r.stdout + r.stderr
    port = free_port()
    r = subprocess.run(lbcs("replay", str(bad), "--rate", "50", "--listen", f"tcp/127.0.0.1:{port}",
                            "--sync-timeout", "0", "--log-level", "ERROR"),
                       cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert r.returncode == 0 and "chunks damaged" in r.stderr and "replayed" in r.stderr, r.stderr


def test_report_and_speeds_show_applied_beside_commanded(live_recording: Path, tmp_path: Path) -> None:
    from services.tools.analysis import load_recording
    from sim_plant.analysis.plots import plot_speeds

    out = tmp_path / "live.json"
    r = subprocess.run(lbcs("report", str(live_recording), "--json", str(out)), cwd=ROOT, capture_output=True,
                       text=True, timeout=90)
    rep = json.loads(out.read_text())
    a = rep["applied_speeds"]
    # the synthetic plant poses say v = 0 throughout while the commands move the swarm
    assert a["mean_abs_v_applied"] == 0.0 and a["mean_abs_v_commanded"] > 0.1
    assert a["most_held_fraction"] > 0.9 and set(a["held_fraction"]) == {"ugv0", "ugv1", "ugv2", "ugv3"}
    assert "applied speeds" in r.stdout and "% of the ticks" in r.stdout
    assert rep["controller_timing"]["compute_ms"]["median"] == pytest.approx(0.001)
    loaded = load_recording(live_recording)
    fig = plot_speeds(loaded.log, loaded.scenario, applied=loaded.applied_v)
    labels = [ln.get_label() for ln in fig.axes[0].lines]
    assert "ugv0 applied" in labels and "ugv0 commanded" in labels
    applied_line = next(ln for ln in fig.axes[0].lines if ln.get_label() == "ugv0 applied")
    assert max(applied_line.get_ydata()) == 0.0


def test_sim_export_says_not_measured_and_scenes_are_one_sample(sim_recording, tmp_path: Path) -> None:
    from interfaces.codec import decode
    from interfaces.recording import SCENE_TOPIC, read_messages
    from interfaces.messages import ControllerStatus

    path, result = sim_recording
    statuses = [decode(ControllerStatus, m.payload) for m in read_messages(path, f"{PREFIX}/controller/status")]
    assert statuses and all(s.pose_age_ns == () for s in statuses)  # nothing written that was not measured
    out = tmp_path / "r.json"
    r = subprocess.run(lbcs("report", str(path), "--json", str(out)), cwd=ROOT, capture_output=True, text=True,
                       timeout=90)
    rep = json.loads(out.read_text())
    assert rep["controller_timing"] == {"lateness_ms": "not measured", "compute_ms": "not measured",
                                        "pose_age_ms": "not measured"}
    assert "tick lateness not measured" in r.stdout
    # every vehicle of every scene at the same log sample (the first one was a sample ahead)
    log = result.log
    scenes = [json.loads(m.payload) for m in read_messages(path, SCENE_TOPIC, include_derived=True)]
    assert len(scenes) > 10
    for sc in scenes:
        arrows = next(e for e in sc["entities"] if e["id"] == "vehicles")["arrows"]
        xy = np.array([[a["pose"]["position"]["x"], a["pose"]["position"]["y"]] for a in arrows])
        # the samples each vehicle's drawn pose matches exactly (several once the swarm is at rest)
        ks = [set(np.nonzero((log.poses[:, i, 0] == xy[i, 0]) & (log.poses[:, i, 1] == xy[i, 1]))[0])
              for i in range(len(arrows))]
        assert all(ks) and set.intersection(*ks), [sorted(k)[:3] for k in ks]


# ----------------------------------------------------------------------------------------------
# Swarm-wide messages in a recording


def _batched_copy(src: Path, dst: Path) -> None:
    """The same recording with every instant's poses as one PoseBatch and every tick's commands
    as one CommandBatch (what the batched plant and controller put on the bus)."""
    from interfaces.batches import command_batch, pose_batch
    from interfaces.codec import decode, encode
    from interfaces.keys import Keys
    from interfaces.recording import McapRecorder, read_messages, read_metadata
    from interfaces.messages import Command, Pose

    k = Keys(PREFIX)
    groups: dict[tuple[str, int], tuple[int, list]] = {}
    others = []
    for m in read_messages(src):
        cls = k.message_type_for_key(m.key)
        if cls in (Pose, Command):
            msg = decode(cls, m.payload)
            bkey = (k.commands if cls is Command else k.plant_poses if "/plant/" in m.key else k.poses)
            when = msg.tick if cls is Command and msg.pose_seq >= 0 else msg.stamp_ns
            log, items = groups.setdefault((bkey, when), (m.log_time_ns, []))
            items.append(msg)
        else:
            others.append((m.log_time_ns, m.key, m.payload))
    for (bkey, _), (log, items) in groups.items():
        batch = command_batch(items, 0) if bkey == k.commands else pose_batch(items, 0)
        others.append((log, bkey, encode(batch)))
    scenario = json.loads(read_metadata(src)["lbcs.recording"]["scenario"])
    with McapRecorder(dst, scenario=scenario) as out:
        for t, key, payload in sorted(others, key=lambda item: item[0]):
            out.write(key, payload, t)


def test_rerun_report_and_scene_read_batched_recordings(live_recording: Path, tmp_path: Path) -> None:
    from interfaces.recording.foxglove import SCENE_TOPIC
    from interfaces.recording import read_messages

    batched = tmp_path / "batched.mcap"
    _batched_copy(live_recording, batched)
    topics = {m.key for m in read_messages(batched)}
    assert f"{PREFIX}/plant/poses" in topics and f"{PREFIX}/vehicle/cmds" in topics
    assert not any(t.endswith("/pose") or t.endswith("/cmd") for t in topics)
    r = subprocess.run(lbcs("rerun", str(batched)), cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "IDENTICAL" in r.stdout and "160 ticks x 4 vehicles" in r.stdout
    reports = []
    for path in (live_recording, batched):
        out = tmp_path / f"{path.stem}.json"
        subprocess.run(lbcs("report", str(path), "--json", str(out), "--quiet"), cwd=ROOT, capture_output=True,
                       text=True, timeout=90)
        reports.append(json.loads(out.read_text()))
    for key in ("n", "steps", "xi", "collision_free", "min_separation", "final_centroid_error",
                "vehicle_distance_to_target_m", "applied_speeds", "max_speed"):
        assert key in reports[0] and reports[1][key] == reports[0][key], key
    scenes = [json.loads(m.payload) for m in read_messages(batched, include_derived=True) if m.key == SCENE_TOPIC]
    texts = {t["text"] for e in scenes[-1]["entities"] if e["id"] == "vehicles" for t in e["texts"]}
    assert texts == {"ugv0", "ugv1", "ugv2", "ugv3"}
