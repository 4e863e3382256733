"""Getting the mission from the mission service's queryable (late joiners, restarts)."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from interfaces.codec import try_decode
from interfaces.keys import Keys
from interfaces.messages import Mission, Pose
from interfaces.scenario import Scenario, ScenarioError, scenario_from_dict

LOG = logging.getLogger("lbcs.mission_client")


def fetch_mission(session: zenoh.Session, keys: Keys, stop: threading.Event,
                  timeout_s: float = 30.0, hint: str = "") -> tuple[Mission, Scenario] | None:
    """Ask ``keys.mission`` until a valid mission answers; None on timeout (logged as an error,
    with ``hint`` appended) or stop."""
    start = time.monotonic()
    deadline, warned = start + timeout_s, False
    while not stop.is_set() and time.monotonic() < deadline:
        if not warned and time.monotonic() - start > 5.0:
            warned = True  # say so within seconds, not at the timeout
            LOG.warning("no mission answers on %s yet; is `lbcs up` or `lbcs mission` running, and "
                        "can this process reach it (--connect, --prefix)? still trying for %.0f s",
                        keys.mission, deadline - time.monotonic())
        for reply in session.get(keys.mission, timeout=1.0):
            if reply.ok is None:
                continue
            result = try_decode(Mission, reply.ok.payload.to_bytes())
            if result.msg is None:
                LOG.warning("mission reply rejected: %s", result.reason)
                continue
            try:
                return result.msg, scenario_from_dict(result.msg.scenario)
            except ScenarioError as exc:  # decode validated it; a newer schema could still differ
                LOG.warning("mission %s rejected: %s", result.msg.mission_id, exc)
        stop.wait(0.2)
    if not stop.is_set():
        LOG.error("no mission answered on %s within %.0f s (--mission-timeout): start `lbcs mission` "
                  "or `lbcs up` first, check --connect and --prefix%s", keys.mission, timeout_s, hint)
    return None


def fetch_last_poses(session: zenoh.Session, keys: Keys, timeout_s: float = 1.0) -> list[Pose]:
    """The latest raw pose of each vehicle as the mission service last saw it (may be empty)."""
    poses: list[Pose] = []
    # Every reply has the same key: without NONE, Zenoh's consolidation would keep only one.
    replies = session.get(keys.mission_poses, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is None:
            continue
        result = try_decode(Pose, reply.ok.payload.to_bytes())
        if result.msg is None:
            LOG.warning("pose reply rejected: %s", result.reason)
        else:
            poses.append(result.msg)
    return poses
