"""A measurement beside the plant port: pose-to-command latency as the plant sees it (``--latency-out``)."""

from __future__ import annotations

import json


class LatencyLog:
    """Pose-to-command latency at the plant: command receipt minus the stamp of the pose it was
    computed from, and minus the controller tick it belongs to (both wall ns); per-vehicle
    Commands and CommandBatches (one figure per batch, from its oldest pose) kept apart."""

    def __init__(self, path: str, capacity: int = 2_000_000) -> None:
        self.path = path
        self.lists: dict[str, list[int]] = {k: [] for k in (
            "pose_to_command_ns", "tick_to_plant_ns", "batch_pose_to_command_ns", "batch_tick_to_plant_ns")}
        self.capacity = capacity

    def add(self, total_ns: int, from_tick_ns: int, batch: bool = False) -> None:
        head = "batch_" if batch else ""
        if len(self.lists[head + "pose_to_command_ns"]) < self.capacity:
            self.lists[head + "pose_to_command_ns"].append(total_ns)
            self.lists[head + "tick_to_plant_ns"].append(from_tick_ns)

    def write(self) -> None:
        with open(self.path, "w", encoding="utf-8") as f:
            json.dump(self.lists, f)
