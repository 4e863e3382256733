"""An offline simulation written into the live recording layout, so one tool reads both.

:func:`write_sim_mcap` turns a :class:`sim_plant.simulate.SimResult` into an MCAP file with the
channels ``lbcs record`` writes (default prefix ``lbcs/default``): a Mission and an Impairment
at t = 0, then at every log sample k, for every vehicle, a Pose on ``plant/{vid}/pose`` (true
pose) and on ``vehicle/{vid}/pose`` (what the controller saw: the same offline), a Command on
``vehicle/{vid}/cmd`` (pose_seq = k, tick = k) and one ControllerStatus; a MissionStatus at the
end. ``log_time`` = ``stamp_ns`` = ``start_ns + t``. The ``lbcs.recording`` metadata record
(written by :class:`interfaces.recording.McapRecorder`) also holds the summary (``sim_summary``,
its presence marks an offline export) and ``not_measured``: the ControllerStatus
fields an offline run does not measure (tick lateness, compute time, pose age). Those carry no
value (``pose_age_ns`` is empty) or the placeholder 0 that the message's schema requires
(``lateness_ns``, ``compute_ns``); readers (``lbcs report``) show them as "not measured".
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from interfaces.codec import encode
from interfaces.keys import DEFAULT_PREFIX, Keys
from interfaces.recording import McapRecorder
from interfaces.messages import Command, ControllerStatus, Impairment, Mission, MissionStatus, Pose
from interfaces.scenario import scenario_to_dict

NOT_MEASURED = "ControllerStatus.lateness_ns,ControllerStatus.compute_ns,ControllerStatus.pose_age_ns"

if TYPE_CHECKING:  # pragma: no cover
    from sim_plant.simulate import SimResult


PROGRESS_EVERY = 200  # log samples between two progress calls


def write_sim_mcap(result: "SimResult", path: str | Path, *, prefix: str = DEFAULT_PREFIX,
                   start_ns: int | None = None, mission_id: str | None = None,
                   progress: Callable[[int, int], None] | None = None) -> Path:
    """Write ``result`` as a recording at ``path``; returns the path. ``progress(done, total)``
    is called every ``PROGRESS_EVERY`` log samples and at the end (a long run is tens of MB)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sc, log, summary = result.scenario, result.log, result.summary
    keys = Keys(prefix)
    ids = sc.vehicle_ids or tuple(f"ugv{i}" for i in range(sc.n))
    t0 = time.time_ns() if start_ns is None else int(start_ns)
    mid = mission_id or f"sim-{sc.name}"
    scen = scenario_to_dict(sc)
    n_sub = int(log.lyapunov.shape[1])
    switch_times = [float(x) for x in summary.switch_times]
    t_conv = summary.t_converged
    target = sc.target[:2]
    meta = {"sim_summary": json.dumps(summary.to_json()), "not_measured": NOT_MEASURED}
    with McapRecorder(path, prefix=prefix, scenario=scen, metadata=meta) as rec:
        rec.write(keys.mission, encode(Mission(seq=0, stamp_ns=t0, mission_id=mid, scenario=scen)), t0)
        im = sc.impairment
        rec.write(keys.impairment, encode(Impairment(
            seq=0, stamp_ns=t0, xi=float(summary.xi), xi_seed=int(sc.noise.seed),
            pos_sigma_m=0.0, heading_sigma_rad=0.0, delay_ms=0.0, jitter_ms=0.0, drop_prob=0.0,
            seed=int(im.seed))), t0)
        lyap_ok = np.all(np.isfinite(log.lyapunov), axis=1)
        last_counts = () if result.safety is None else tuple(result.safety.interventions.tolist())
        total = len(log.t)
        for k in range(total):
            if progress is not None and k % PROGRESS_EVERY == 0:
                progress(k, total)
            st = t0 + round(float(log.t[k]) * 1e9)
            for i, vid in enumerate(ids):
                x, y, th = (float(a) for a in log.poses[k, i])
                v, w = float(log.v[k, i]), float(log.w[k, i])
                pose = encode(Pose(vehicle_id=vid, seq=k, stamp_ns=st, x_m=x, y_m=y, theta_rad=th,
                                   v_m_s=v, w_rad_s=w))
                rec.write(keys.plant_pose(vid), pose, st)
                rec.write(keys.pose(vid), pose, st)
                rec.write(keys.command(vid), encode(Command(
                    vehicle_id=vid, seq=k, stamp_ns=st, v_m_s=v, w_rad_s=w,
                    vx_m_s=v * math.cos(th), vy_m_s=v * math.sin(th), pose_seq=k, pose_stamp_ns=st,
                    tick=k, hold=False)), st)
            c = log.centroid[k]
            t = float(log.t[k])
            rec.write(keys.controller_status, encode(ControllerStatus(
                seq=k, stamp_ns=st, tick=k, subsystem=int(log.p[k]), n_subsystems=n_sub,
                lyapunov=tuple(float(a) for a in log.lyapunov[k]) if lyap_ok[k] else (),
                centroid_x_m=float(c[0]), centroid_y_m=float(c[1]),
                distance_to_target_m=float(np.hypot(*(c - target))), lateness_ns=0, compute_ns=0,
                missed_ticks=0, pose_age_ns=(), stale=(),
                switch_times_s=tuple(s for s in switch_times if s <= t + 1e-9),
                stalled=summary.stalled and k == len(log.t) - 1,
                converged=t_conv is not None and t >= float(t_conv) - 1e-9,
                rejected=0, mission_id=mid, safety_filter=result.safety is not None,
                # the run's totals, known at its end
                interventions=last_counts if k == len(log.t) - 1 else ())), st)
        st_end = t0 + round(float(log.t[-1]) * 1e9)
        state = "succeeded" if summary.converged else ("failed" if summary.stalled else "aborted")
        sep = summary.min_separation
        rec.write(keys.mission_status, encode(MissionStatus(
            seq=0, stamp_ns=st_end, mission_id=mid, state=state, reason=summary.stop_reason,
            landmark_index=int(log.p[-1]), n_landmarks=n_sub - 1,
            distance_to_target_m=float(np.hypot(*(log.centroid[-1] - target))),
            min_separation_m=float(sep) if sep is not None and math.isfinite(sep) else -1.0,
            collisions=0 if summary.collision_free else 1, stalled=summary.stalled,
            elapsed_s=float(log.t[-1]))), st_end)
    if progress is not None:
        progress(total, total)
    return path
