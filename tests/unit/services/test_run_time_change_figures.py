"""The figures mark run-time parameter and impairment changes, and show the smallest
inter-vehicle distance over time against 2 r_V (sim_plant/analysis/plots.py; the markers of a
recording: services/tools/analysis.py change_markers)."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces.messages import Impairment, ParamChange
from interfaces.scenario import load_scenario
from services.launch.up import default_scenario
from services.tools.analysis import change_markers
from sim_plant.analysis.plots import Marker, plot_lyapunov, plot_separation, separation_series, write_figures
from sim_plant.simulate import SimLog

T0 = 1_000_000_000


def two_vehicles_pass(k: int = 201) -> SimLog:
    """v0 still at the origin, v1 passing it at 5 m closest, at t = 10 s."""
    t = np.linspace(0.0, 20.0, k)
    poses = np.zeros((k, 2, 3))
    poses[:, 1, 0] = t - 10.0
    poses[:, 1, 1] = 5.0
    lyap = np.column_stack([np.exp(-t), np.exp(-t / 2)])
    p = np.where(t < 12.0, 1, 2)
    return SimLog(t=t, poses=poses, v=np.ones((k, 2)) * 0.5, w=np.zeros((k, 2)), lyapunov=lyap, p=p,
                  centroid=poses[:, :, :2].mean(axis=1))


def test_the_separation_series_is_the_closest_pair_at_each_time():
    log = two_vehicles_pass()
    t, d = separation_series(log)
    assert len(t) == len(log.t)
    assert d.min() == pytest.approx(5.0) and t[int(np.argmin(d))] == pytest.approx(10.0)
    assert d[0] == pytest.approx(np.hypot(10.0, 5.0))
    t, d = separation_series(log, max_points=11)
    assert len(t) == 11 and t[-1] == log.t[-1]


def test_changes_are_marked_on_the_time_axes_with_what_changed():
    log, scn = two_vehicles_pass(), load_scenario(default_scenario())
    markers = [Marker(4.0, "param", "beta = 12"), Marker(8.0, "impairment", "drop 0.1")]
    for fig in (plot_separation(log, scn, markers=markers), plot_lyapunov(log, scn, markers=markers)):
        ax = fig.axes[0]
        vertical = {float(line.get_xdata()[0]) for line in ax.lines
                    if len(line.get_xdata()) == 2 and line.get_xdata()[0] == line.get_xdata()[1]}
        assert {4.0, 8.0} <= vertical
        texts = {t.get_text() for t in ax.texts}
        assert {"beta = 12", "drop 0.1"} <= texts
        labels = set(ax.get_legend_handles_labels()[1])
        assert {"parameter change", "impairment change"} <= labels
    ax = plot_separation(log, scn).axes[0]
    bound = 2.0 * scn.geometry.r_v
    assert any(np.allclose(line.get_ydata(), bound) for line in ax.lines), "2 r_V is drawn"
    assert any(t.get_text().startswith("min 5.00 m at t = 10 s") for t in ax.texts)


def test_write_figures_writes_the_separation_beside_the_trajectory(tmp_path):
    paths = write_figures(two_vehicles_pass(), load_scenario(default_scenario()), tmp_path,
                          markers=[Marker(4.0, "param", "beta = 12")])
    assert [p.name for p in paths] == ["trajectory.png", "separation.png", "lyapunov.png", "speeds.png"]
    assert all(p.stat().st_size > 5000 for p in paths)


def imp(stamp_ns: int, **levels) -> Impairment:
    base = dict(seq=0, stamp_ns=stamp_ns, xi=0.0, xi_seed=0, pos_sigma_m=0.0, heading_sigma_rad=0.0, delay_ms=0.0,
                jitter_ms=0.0, drop_prob=0.0, seed=0)
    return Impairment(**{**base, **levels})


def test_a_recordings_changes_become_markers_at_their_mission_time():
    impairments = [imp(T0), imp(T0 + 1_000_000_000), imp(T0 + 2_000_000_000, drop_prob=0.1, delay_ms=40.0),
                   imp(T0 + 3_000_000_000, drop_prob=0.1, delay_ms=40.0), imp(T0 + 5_500_000_000)]
    params = [ParamChange(seq=0, stamp_ns=T0 + 2_400_000_000, mission_id="m", name="controller.beta", value_json="12",
                          applied=True, reason="", from_tick=50, from_stamp_ns=T0 + 2_500_000_000),
              ParamChange(seq=1, stamp_ns=T0 + 3_000_000_000, mission_id="m", name="controller.beta", value_json="-1",
                          applied=False, reason="must be >= 0", from_tick=-1, from_stamp_ns=-1)]
    markers = change_markers(impairments, params, T0)
    assert [(m.t_s, m.kind, m.text) for m in markers] == [
        (2.0, "impairment", "delay 40 ms, drop 0.1"), (2.5, "param", "beta = 12"),
        (5.5, "impairment", "impairments off")]
