"""What the ROS 2 bridge publishes and when: the latest state of every vehicle, a schedule that
spreads the vehicles over the ticks, and the sample budget. No I/O and no clock (``now_s`` is
given), so it is tested without a network.

Rates (wall time: they are what a viewer sees): every vehicle's Odometry and TwistStamped at
``rate_hz``, lowered so that the two together stay within ``budget`` samples a second (n = 1000
at the default 4000/s: 2 Hz each); the vehicles are spread over the ticks (vehicle i on the ticks
where (tick + i) % k == 0), so the CPU is used evenly, not in bursts. A vehicle is published only
when something arrived for it since it was last put: a silent source gives a silent topic, as in ROS.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from interfaces.messages import (
    Command, CommandBatch, ControllerStatus, Health, MissionStatus, Pose, PoseBatch,
)

from services.core.vehicle_input import VehicleInput

TICK_HZ = 20.0  # the bridge's own timer, and the most /clock is put
HEALTH_STALE_S = 3.0


@dataclass(frozen=True)
class Schedule:
    tick_hz: float
    every: int  # a vehicle is due every ``every`` ticks

    @property
    def vehicle_hz(self) -> float:
        return self.tick_hz / self.every


def schedule_for(n_vehicles: int, rate_hz: float, budget_per_s: float) -> Schedule:
    """The per-vehicle rate: ``rate_hz``, or less so that 2 n samples a second fit ``budget_per_s``."""
    if not rate_hz > 0 or not budget_per_s > 0:
        raise ValueError(f"rate {rate_hz} Hz and budget {budget_per_s}/s must both be > 0")
    rate = min(rate_hz, budget_per_s / max(2 * n_vehicles, 1))
    tick_hz = max(TICK_HZ, rate)
    every = max(1, int(round(tick_hz / rate)))
    return Schedule(tick_hz, every)


@dataclass
class Due:
    """What one tick puts: vehicle indices with their values (arrays), plus the status messages."""

    pose_idx: np.ndarray
    pose: dict[str, np.ndarray]
    cmd_idx: np.ndarray
    cmd: dict[str, np.ndarray]
    clock_ns: int | None


class BridgeState:
    """The latest pose and command of every vehicle of the mission (mission order), the latest
    statuses, and which of them the ROS side has not seen yet. Inputs come from Zenoh's threads
    (each call takes the lock briefly); :meth:`due` is called from the bridge's timer."""

    POSE = ("x_m", "y_m", "theta_rad", "v_m_s", "w_rad_s", "stamp_ns")
    CMD = ("v_m_s", "w_rad_s", "stamp_ns")

    def __init__(self, vehicle_ids: tuple[str, ...], schedule: Schedule, inputs: VehicleInput) -> None:
        self.ids = vehicle_ids
        self.schedule = schedule
        self.inputs = inputs
        n = len(vehicle_ids)
        self.pose = {k: np.zeros(n, dtype=np.int64 if k == "stamp_ns" else float) for k in self.POSE}
        self.cmd = {k: np.zeros(n, dtype=np.int64 if k == "stamp_ns" else float) for k in self.CMD}
        self.pose["stamp_ns"][:] = -1
        self.cmd["stamp_ns"][:] = -1
        # Per vehicle: how many updates arrived, and how many had when it was last put. (A
        # version, not the stamp: a stopping controller's zero command may carry its last tick's.)
        self._pose_ver = np.zeros(n, dtype=np.int64)
        self._pose_put = np.zeros(n, dtype=np.int64)
        self._cmd_ver = np.zeros(n, dtype=np.int64)
        self._cmd_put = np.zeros(n, dtype=np.int64)
        self._phase = np.arange(n) % schedule.every
        self._lock = threading.Lock()
        self.mission: MissionStatus | None = None
        self.controller: ControllerStatus | None = None
        self.health: dict[str, tuple[Health, float]] = {}
        self._clock_put = -1

    # -- inputs (Zenoh threads; ``inputs`` checks vehicle, key and stamp, and counts rejects) ----
    def on_pose_batch(self, msg: PoseBatch, key: str, rx_ns: int = 0) -> None:
        rows, idx = self.inputs.accept_batch(msg, key, msg.pose_stamp_ns)
        with self._lock:
            for name, src in (("x_m", msg.x_m), ("y_m", msg.y_m), ("theta_rad", msg.theta_rad),
                              ("v_m_s", msg.v_m_s), ("w_rad_s", msg.w_rad_s), ("stamp_ns", msg.pose_stamp_ns)):
                self.pose[name][idx] = src[rows]
            self._pose_ver[idx] += 1

    def on_pose(self, msg: Pose, key: str, rx_ns: int = 0) -> None:
        i = self.inputs.accept(msg, key)
        if i is None:
            return
        with self._lock:
            for name in self.POSE:
                self.pose[name][i] = getattr(msg, name)
            self._pose_ver[i] += 1

    def on_command_batch(self, msg: CommandBatch, key: str, rx_ns: int = 0) -> None:
        rows, idx = self.inputs.accept_batch(msg, key, msg.stamp_ns)
        with self._lock:
            self.cmd["v_m_s"][idx] = msg.v_m_s[rows]
            self.cmd["w_rad_s"][idx] = msg.w_rad_s[rows]
            self.cmd["stamp_ns"][idx] = msg.stamp_ns
            self._cmd_ver[idx] += 1

    def on_command(self, msg: Command, key: str, rx_ns: int = 0) -> None:
        i = self.inputs.accept(msg, key)
        if i is None:
            return
        with self._lock:
            self.cmd["v_m_s"][i], self.cmd["w_rad_s"][i], self.cmd["stamp_ns"][i] = msg.v_m_s, msg.w_rad_s, msg.stamp_ns
            self._cmd_ver[i] += 1

    def on_mission_status(self, msg: MissionStatus, key: str = "", rx_ns: int = 0) -> None:
        self.mission = msg

    def on_controller_status(self, msg: ControllerStatus, key: str = "", rx_ns: int = 0) -> None:
        self.controller = msg

    def on_health(self, msg: Health, now_s: float) -> None:
        self.health[msg.service] = (msg, now_s)

    # -- output (the bridge's timer) -----------------------------------------------------------
    def due(self, tick: int, clock_ns: int | None = None) -> Due:
        """The vehicles whose turn it is and that have something new, marked as put; and
        ``clock_ns`` (the service's own gated clock, None: not followed) if it has advanced."""
        turn = self._phase == (-tick) % self.schedule.every
        with self._lock:
            pose_idx = np.flatnonzero(turn & (self._pose_ver > self._pose_put))
            cmd_idx = np.flatnonzero(turn & (self._cmd_ver > self._cmd_put))
            pose = {k: v[pose_idx] for k, v in self.pose.items()}  # fancy indexing copies
            cmd = {k: v[cmd_idx] for k, v in self.cmd.items()}
            self._pose_put[pose_idx] = self._pose_ver[pose_idx]
            self._cmd_put[cmd_idx] = self._cmd_ver[cmd_idx]
        clock = None
        if clock_ns is not None and clock_ns > self._clock_put:
            clock = self._clock_put = clock_ns
        return Due(pose_idx, pose, cmd_idx, cmd, clock)

    def stale_services(self, now_s: float) -> set[str]:
        return {s for s, (_, seen) in self.health.items() if now_s - seen > HEALTH_STALE_S}
