"""The plant API: what a backend is and what it exchanges with the plant port. No Zenoh here.

A *backend* moves vehicles: the simulated RK4 swarm (:mod:`services.plant.swarm`), MAVLink rovers
(:mod:`services.mavlink.bridge`), or anything a user writes (docs/plant_backends.md). It has

* ``ids``: the vehicles it serves (some of the mission's, in any order);
* ``sample(timeout_s) -> PoseSample | None``: the poses measured since the last call (it may
  wait up to ``timeout_s`` for the first one);
* ``apply(commands: CommandSet)``: the velocity each vehicle should drive at now;
* ``close()``: called on stop, after a last ``apply`` of zero velocity.

Optional capabilities, used when present:

* :class:`Steppable`, ``advance_to(t_ns)``: its vehicles move only when told. The plant driver
  then owns the clock (wall time on a fixed grid, simulated time at a speed-up, lockstep with the
  controller) and advances it on the physics grid of the mission. Without it the backend runs
  in its own real time and stamps its poses in wall ns.
* :class:`Restorable`, ``restore(poses)``: start from these poses (a restarted plant carries on
  where the vehicles are instead of teleporting them back to the scenario's start).
* ``pose_form`` (``"batch"``, ``"vehicle"`` or ``"both"``) and ``command_timeout_s``
  attributes: the backend's defaults for ``--pose-form`` and ``--command-timeout``.

A backend is made by a factory, ``FACTORY(scenario, ids[, options])``: the mission's
:class:`interfaces.scenario.Scenario`, the vehicles asked for, and :class:`BackendOptions` (only
to a factory that takes a third argument).
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import numpy as np

from sim_plant.command_hold import DRIVING, HOLDING, NO_COMMAND, STATE_NAMES, TIMED_OUT

__all__ = ["DRIVING", "HOLDING", "NO_COMMAND", "STATE_NAMES", "TIMED_OUT", "BackendOptions", "CommandSet",
           "PlantBackend", "PoseSample", "Restorable", "Steppable", "make_backend", "steps"]

POSE_FORMS = ("batch", "vehicle", "both")


@dataclass(frozen=True)
class PoseSample:
    """Poses of some of a backend's vehicles: ``index`` into the backend's ``ids`` (int64, (k,)),
    then per entry the stamp on the plant's clock (ns: when the pose was measured or received)
    and the pose (ENU world frame, m, rad) with the velocity being applied (m/s, rad/s)."""

    index: np.ndarray
    stamp_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    theta_rad: np.ndarray
    v_m_s: np.ndarray
    w_rad_s: np.ndarray

    @classmethod
    def of_all(cls, stamp_ns: int, state: np.ndarray, v_m_s: np.ndarray, w_rad_s: np.ndarray) -> "PoseSample":
        """Every vehicle at one instant: ``state`` (n, 3) as x, y, theta."""
        n = state.shape[0]
        return cls(np.arange(n, dtype=np.int64), np.full(n, stamp_ns, dtype=np.int64), state[:, 0],
                   state[:, 1], state[:, 2], v_m_s, w_rad_s)

    def without(self, drop: np.ndarray) -> "PoseSample":
        """The entries whose index is not in ``drop`` (fault injection: silenced vehicles)."""
        keep = ~np.isin(self.index, drop)
        return PoseSample(*(a[keep] for a in (self.index, self.stamp_ns, self.x_m, self.y_m,
                                              self.theta_rad, self.v_m_s, self.w_rad_s)))


@dataclass(frozen=True)
class CommandSet:
    """What each of a backend's vehicles should drive at now, in the order of its ``ids``:
    ``v_m_s``, ``w_rad_s`` (already zero where the vehicle is not driving, and within the
    mission's limits), ``state`` (DRIVING, NO_COMMAND, TIMED_OUT or HOLDING; int8) and ``fresh``
    (bool; None: every one): the command is still within the safety layer's lag of its stamp.
    A backend whose vehicles keep driving on a target by themselves (ArduPilot's GUID_TIMEOUT)
    sends a driving command only while it is fresh and then lets the vehicle's own timeout run,
    so the vehicle stops when the layer assumed; a backend that is told every step ignores it."""

    v_m_s: np.ndarray
    w_rad_s: np.ndarray
    state: np.ndarray
    fresh: np.ndarray | None = None

    @classmethod
    def stop(cls, n: int) -> "CommandSet":
        """Zero velocity for ``n`` vehicles (no command)."""
        return cls(np.zeros(n), np.zeros(n), np.full(n, NO_COMMAND, dtype=np.int8))

    def reason(self, i: int) -> str:
        """Why vehicle ``i`` is not driving ('' when it is)."""
        return STATE_NAMES[int(self.state[i])]

    def is_fresh(self, i: int) -> bool:
        """Whether vehicle ``i``'s command may still be sent (see the class docstring)."""
        return self.fresh is None or bool(self.fresh[i])


class PlantBackend(Protocol):
    """What moves the vehicles behind the plant port (see the module docstring)."""

    ids: tuple[str, ...]

    def sample(self, timeout_s: float) -> PoseSample | None: ...

    def apply(self, commands: CommandSet) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class Steppable(Protocol):
    """A backend whose vehicles move only when told, so the driver can own the clock."""

    def advance_to(self, t_ns: int) -> None:
        """Move the vehicles to ``t_ns`` (the driver's clock, ns) at the velocities last applied;
        the first call only sets the clock. ``sample`` then returns poses stamped ``t_ns``."""


@runtime_checkable
class Restorable(Protocol):
    """A backend that can start from given poses."""

    def restore(self, poses: PoseSample) -> None:
        """Put the vehicles ``poses.index`` at these poses (before the first ``advance_to``)."""


def steps(backend: object) -> bool:
    """True when ``backend`` (an instance, or a class) can step: it has ``advance_to``."""
    return callable(getattr(backend, "advance_to", None))


@dataclass(frozen=True)
class BackendOptions:
    """What the command line gives a backend beyond the mission and the vehicles asked for.

    ``settings``: ``--backend-option KEY=VALUE`` pairs, for a user's backend. ``args`` and
    ``service``: the parsed command line and the running service, for the in-tree backends that
    have options of their own and publish more than poses (MAVLink link health).
    """

    steering_limit: bool = False
    settings: Mapping[str, str] = field(default_factory=dict)
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("lbcs.plant"))
    args: Any = None
    service: Any = None


def make_backend(factory: Callable[..., Any], scenario: Any, ids: tuple[str, ...],
                 options: BackendOptions) -> PlantBackend:
    """``factory(scenario, ids, options)``, or ``factory(scenario, ids)`` if it takes two."""
    try:
        inspect.signature(factory).bind(scenario, ids, options)
    except TypeError:
        return factory(scenario, ids)
    except ValueError:  # no signature to inspect (a builtin): the documented two arguments
        return factory(scenario, ids)
    return factory(scenario, ids, options)
