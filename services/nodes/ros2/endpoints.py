"""Where the bridge meets ROS 2 (imported by ``lbcs up`` too, so it imports nothing heavy).

The bridge keeps two Zenoh sessions: one in the lbcs network, like every service, and one on
the ROS 2 side, where the ROS keys are put and the ``@ros2_lv`` tokens declared. ROS 2 nodes on
rmw_zenoh find each other through a Zenoh router (``ros2 run rmw_zenoh_cpp rmw_zenohd``,
listening on port 7447, where every node connects by default). So by default the ROS side is a
peer connected to that router; the lbcs control network itself is never opened to the ROS side.
When the lbcs system itself holds port 7447 (``lbcs up`` started first), no rmw_zenohd can run
there: the ROS side then becomes the router ROS 2 nodes connect to, on a port of its own.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass

from interfaces.session import validate_endpoint

from services.core.ports import free_port, port_is_free

ROS_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"  # rmw_zenohd's default (DEFAULT_RMW_ZENOH_ROUTER_CONFIG.json5)
ROS_ROUTER_PORT = 7447
FALLBACK_LISTEN_PORT = 7448


@dataclass(frozen=True)
class RosSide:
    """The ROS-side session: ``mode`` router when ROS 2 nodes connect to it, peer otherwise."""

    connect: tuple[str, ...]
    listen: tuple[str, ...]
    note: str = ""  # what a ROS 2 user must do to connect, when it is not the default

    @property
    def mode(self) -> str:
        return "router" if self.listen else "peer"


def port_of(endpoint: str) -> int | None:
    tail = endpoint.split("#", 1)[0].split("?", 1)[0].rpartition(":")[2]
    return int(tail) if tail.isdigit() else None


def resolve_ros_side(connect: tuple[str, ...], listen: tuple[str, ...],
                     lbcs_endpoints: tuple[str, ...]) -> RosSide:
    """The ROS side asked for, or the default: rmw_zenohd at 7447, unless lbcs itself is there."""
    if connect or listen:
        return RosSide(tuple(connect), tuple(listen))
    if ROS_ROUTER_PORT not in {port_of(ep) for ep in lbcs_endpoints}:
        return RosSide((ROS_ROUTER_ENDPOINT,), ())
    port = FALLBACK_LISTEN_PORT if port_is_free("127.0.0.1", FALLBACK_LISTEN_PORT) else free_port()
    ep = f"tcp/127.0.0.1:{port}"
    note = (f"lbcs listens on port {ROS_ROUTER_PORT} itself, where ROS 2 nodes look for rmw_zenohd: "
            f"the ROS 2 bridge is their router on {ep} instead; in each ROS 2 shell: export "
            f"RMW_IMPLEMENTATION=rmw_zenoh_cpp ZENOH_CONFIG_OVERRIDE='connect/endpoints=[\"{ep}\"]' "
            f"(or start rmw_zenohd before lbcs)")
    return RosSide((), (ep,), note)


def check_domain_id(domain_id: int) -> int:
    # DDS allows 0..232; rmw_zenoh takes any size_t: keep what every ROS 2 middleware accepts.
    if isinstance(domain_id, bool) or not isinstance(domain_id, int) or not 0 <= domain_id <= 232:
        raise ValueError(f"ROS domain id {domain_id!r}: must be an integer in 0..232")
    return domain_id


def _endpoint(text: str) -> str:
    try:
        return validate_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _domain(text: str) -> int:
    try:
        return check_domain_id(int(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def default_domain_id() -> int:
    """$ROS_DOMAIN_ID as ROS 2 reads it (unset or empty: 0)."""
    text = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not text:
        return 0
    try:
        return check_domain_id(int(text))
    except ValueError:
        raise ValueError(f"ROS_DOMAIN_ID={text!r} in the environment: must be an integer in 0..232") from None


def add_ros_arguments(parser: argparse.ArgumentParser) -> None:
    """The ROS-side options, shared with ``lbcs up --ros2``."""
    group = parser.add_argument_group("ROS 2 (rmw_zenoh)")
    group.add_argument("--ros-domain-id", type=_domain, default=None, metavar="N",
                       help="ROS_DOMAIN_ID of the topics (default: $ROS_DOMAIN_ID, else 0)")
    group.add_argument("--ros-connect", metavar="EP", action="append", type=_endpoint, default=[],
                       help="the ROS 2 side's Zenoh router (rmw_zenohd) to connect to (repeatable; default "
                            "tcp/127.0.0.1:7447, unless lbcs itself listens there: then --ros-listen "
                            "tcp/127.0.0.1:7448)")
    group.add_argument("--ros-listen", metavar="EP", action="append", type=_endpoint, default=[],
                       help="be the Zenoh router ROS 2 nodes connect to, on EP (repeatable; for a machine "
                            "without rmw_zenohd: point ROS 2 at it with ZENOH_CONFIG_OVERRIDE)")
