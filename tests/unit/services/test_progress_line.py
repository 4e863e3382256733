"""What `lbcs up` says while a mission runs and when it ends (services/launch/progress.py)."""

from __future__ import annotations

import pytest

from interfaces.messages import Impairment, MissionStatus, ParamChange
from services.launch.progress import RunTimeChanges, TimeLeft, impairment_text, outcome_line


def imp(**levels) -> Impairment:
    base = dict(seq=0, stamp_ns=0, xi=0.0, xi_seed=0, pos_sigma_m=0.0, heading_sigma_rad=0.0, delay_ms=0.0,
                jitter_ms=0.0, drop_prob=0.0, seed=0)
    return Impairment(**{**base, **levels})


def change(name: str, value: str, applied: bool = True) -> ParamChange:
    return ParamChange(seq=0, stamp_ns=0, mission_id="m", name=name, value_json=value, applied=applied,
                       reason="" if applied else "no", from_tick=3 if applied else -1,
                       from_stamp_ns=1 if applied else -1)


def status(**kw) -> MissionStatus:
    base = dict(seq=0, stamp_ns=0, mission_id="m", state="running", reason="", landmark_index=2, n_landmarks=2,
                distance_to_target_m=63.61, min_separation_m=3.41, collisions=0, stalled=False, elapsed_s=54.45)
    return MissionStatus(**{**base, **kw})


def test_the_remaining_path_is_the_gap_to_the_active_goal_plus_the_legs_ahead():
    tl = TimeLeft([[10.0, 0.0], [10.0, 10.0]], [20.0, 10.0])
    assert tl.remaining(1, (0.0, 0.0)) == pytest.approx(10.0 + 10.0 + 10.0)
    assert tl.remaining(2, (10.0, 5.0)) == pytest.approx(5.0 + 10.0)
    assert tl.remaining(3, (20.0, 7.0)) == pytest.approx(3.0)
    assert tl.remaining(9, (20.0, 10.0)) == pytest.approx(0.0)  # past the last goal: the target


def test_the_time_left_comes_from_the_recent_progress_and_says_its_basis():
    tl = TimeLeft([[10.0, 0.0]], [20.0, 0.0], window_s=20.0, min_span_s=5.0)
    assert tl.estimate() is None
    for k in range(11):  # 0.5 m/s along x for 10 s
        tl.add(float(k), 1, (0.5 * k, 0.0))
    est = tl.estimate()
    assert est is not None
    assert est.speed_m_s == pytest.approx(0.5) and est.remaining_m == pytest.approx(15.0)
    assert est.mission_s == pytest.approx(30.0)
    assert est.text(2.0) == "~15 s left (path 15 m left at 0.50 m/s)"  # wall time at 2x
    assert est.text(None) == "~30 s of mission time left (path 15 m left at 0.50 m/s)"


def test_no_estimate_while_the_swarm_is_not_getting_closer():
    tl = TimeLeft([[10.0, 0.0]], [20.0, 0.0], min_span_s=5.0)
    for k in range(11):
        tl.add(float(k), 1, (0.0, 0.0))  # at rest
    assert tl.estimate() is None
    tl2 = TimeLeft([[10.0, 0.0]], [20.0, 0.0], min_span_s=5.0)
    for k in range(3):
        tl2.add(float(k), 1, (float(k), 0.0))  # moving, but for 2 s only
    assert tl2.estimate() is None


def test_the_window_forgets_old_progress():
    tl = TimeLeft([[100.0, 0.0]], [200.0, 0.0], window_s=10.0, min_span_s=1.0)
    for k in range(21):  # fast for 10 s, then slow
        x = 2.0 * k if k <= 10 else 20.0 + 0.5 * (k - 10)
        tl.add(float(k), 1, (x, 0.0))
    assert tl.estimate().speed_m_s == pytest.approx(0.5)


def test_impairments_and_parameter_changes_in_force():
    assert impairment_text(None) == "" and impairment_text(imp()) == ""
    assert impairment_text(imp(drop_prob=0.1, delay_ms=50.0)) == "delay 50 ms, drop 0.1"
    ch = RunTimeChanges()
    assert ch.text() == ""
    ch.on_impairment(imp(xi=0.5))
    ch.on_param(change("controller.beta", "12"), 3.0)
    ch.on_param(change("controller.gamma", "-1", applied=False), 4.0)  # rejected: not in force
    assert ch.text() == "impaired: xi 0.5  params beta=12"
    for i, name in enumerate(("alpha", "delta", "zeta", "beta")):
        ch.on_param(change(f"controller.{name}", str(i)), 5.0 + i)
    assert ch.text().endswith("params delta=1, zeta=2, beta=3 (+1)")  # the latest three, beta moved last
    assert [t for t, _ in ch.param_times] == [3.0, 5.0, 6.0, 7.0, 8.0]


def test_the_outcome_line_after_ctrl_c_has_every_figure():
    line = outcome_line("aborted", "", status(), speed="; asked 1x, achieved 0.98x",
                        interrupted_by="the user (Ctrl-C)")
    assert line == ("lbcs up: mission aborted by the user (Ctrl-C) at t = 54.5 s, landmark 2/3, distance to target "
                    "63.61 m, min sep 3.41 m, collisions 0; asked 1x, achieved 0.98x; restarts: none")
    assert "before the mission started" in outcome_line("aborted", "", None, interrupted_by="SIGTERM")
    assert "min sep -" in outcome_line("succeeded", "ok", status(min_separation_m=-1.0))
