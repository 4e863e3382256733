"""Between the swarm-wide messages (PoseBatch, CommandBatch) and the per-vehicle ones.

For tools (replay, rerun, report, a relay of a few vehicles) that think in per-vehicle
messages: these loop over vehicles in Python, so the live hot paths use the arrays directly.
An entry of a batch and the per-vehicle message built from it carry the same seq and stamp
(``Pose.seq`` = ``PoseBatch.pose_seq[i]``), so a command names its pose in either form.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from interfaces.messages import Command, CommandBatch, Pose, PoseBatch


def pose_at(batch: PoseBatch, i: int) -> Pose:
    """The per-vehicle Pose of entry ``i`` of ``batch``."""
    return Pose(vehicle_id=batch.vehicle_ids[i], seq=int(batch.pose_seq[i]), stamp_ns=int(batch.pose_stamp_ns[i]),
                x_m=float(batch.x_m[i]), y_m=float(batch.y_m[i]), theta_rad=float(batch.theta_rad[i]),
                v_m_s=float(batch.v_m_s[i]), w_rad_s=float(batch.w_rad_s[i]))


def poses_of(batch: PoseBatch) -> list[Pose]:
    """The per-vehicle Pose of every entry of ``batch``, in its order."""
    return [pose_at(batch, i) for i in range(len(batch.vehicle_ids))]


def pose_batch(poses: Sequence[Pose], seq: int, stamp_ns: int | None = None) -> PoseBatch:
    """One PoseBatch of ``poses`` (distinct vehicles); stamped at the latest pose by default."""
    stamps = np.array([p.stamp_ns for p in poses], dtype=np.int64)
    stamp = int(stamps.max()) if stamp_ns is None and len(poses) else (stamp_ns or 0)
    return PoseBatch(
        seq=seq, stamp_ns=stamp, vehicle_ids=tuple(p.vehicle_id for p in poses),
        pose_seq=np.array([p.seq for p in poses], dtype=np.int64), pose_stamp_ns=stamps,
        x_m=np.array([p.x_m for p in poses], dtype=float), y_m=np.array([p.y_m for p in poses], dtype=float),
        theta_rad=np.array([p.theta_rad for p in poses], dtype=float),
        v_m_s=np.array([p.v_m_s for p in poses], dtype=float),
        w_rad_s=np.array([p.w_rad_s for p in poses], dtype=float))


def command_at(batch: CommandBatch, i: int, seq: int | None = None) -> Command:
    """The per-vehicle Command of entry ``i``; ``seq`` is the batch's unless given."""
    return Command(vehicle_id=batch.vehicle_ids[i], seq=batch.seq if seq is None else seq, stamp_ns=batch.stamp_ns,
                   v_m_s=float(batch.v_m_s[i]), w_rad_s=float(batch.w_rad_s[i]),
                   vx_m_s=float(batch.vx_m_s[i]), vy_m_s=float(batch.vy_m_s[i]),
                   pose_seq=int(batch.pose_seq[i]), pose_stamp_ns=int(batch.pose_stamp_ns[i]),
                   tick=batch.tick, hold=bool(batch.hold[i]))


def commands_of(batch: CommandBatch, seqs: Sequence[int] | None = None) -> list[Command]:
    """The per-vehicle Command of every entry; ``seq`` is the batch's unless ``seqs`` are given."""
    return [command_at(batch, i, None if seqs is None else int(seqs[i])) for i in range(len(batch.vehicle_ids))]


def command_batch(commands: Sequence[Command], seq: int) -> CommandBatch:
    """One CommandBatch of ``commands`` (one tick, distinct vehicles): stamp and tick of the first."""
    first = commands[0]

    def col(name: str, dtype: type) -> np.ndarray:
        return np.array([getattr(c, name) for c in commands], dtype=dtype)

    return CommandBatch(seq=seq, stamp_ns=first.stamp_ns, tick=first.tick,
                        vehicle_ids=tuple(c.vehicle_id for c in commands), v_m_s=col("v_m_s", float),
                        w_rad_s=col("w_rad_s", float), vx_m_s=col("vx_m_s", float),
                        vy_m_s=col("vy_m_s", float), pose_seq=col("pose_seq", np.int64),
                        pose_stamp_ns=col("pose_stamp_ns", np.int64), hold=col("hold", bool))
