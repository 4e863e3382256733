"""The controller's pose table: which vehicles' latest pose is older than a time (the stale
grace reads it through this method, under the table's own lock)."""

from __future__ import annotations

import numpy as np

from interfaces.messages import Pose
from services.nodes.controller import NEWER, PoseTable


def pose(vid: str, stamp_ns: int, seq: int = 0) -> Pose:
    return Pose(vehicle_id=vid, seq=seq, stamp_ns=stamp_ns, x_m=1.0, y_m=2.0, theta_rad=0.0, v_m_s=0.0, w_rad_s=0.0)


def test_older_than_names_the_vehicles_in_the_mask_behind_the_time() -> None:
    table = PoseTable(("a", "b", "c"))
    everyone = np.ones(3, dtype=bool)
    assert table.older_than(everyone, 0).tolist() == [True, True, True]  # no pose yet: missing
    assert table.update(pose("a", 100)) == NEWER and table.update(pose("b", 300)) == NEWER
    assert table.older_than(everyone, 200).tolist() == [True, False, True]
    assert table.older_than(np.array([True, True, False]), 200).tolist() == [True, False, False]
    assert table.update(pose("a", 250, seq=1)) == NEWER
    assert table.older_than(everyone, 200).tolist() == [False, False, True]
