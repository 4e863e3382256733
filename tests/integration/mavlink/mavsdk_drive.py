"""Drive one rover with MAVSDK (the native ``mavsdk`` >= 4 binding), as an outside client would:
``python tests/integration/mavlink/mavsdk_drive.py URL``. Prints one JSON line per step on stdout; exit 0 when every
step MAVSDK reports succeeded. Used by tests/integration/mavlink/test_mavsdk.py, which checks the rover itself.

Steps: connect, the autopilot must be an ArduPilot rover; offboard (-> GUIDED) with a 1 m/s body
velocity; arm; drive 3 s; drop the connection (the targets stop: the rover's guided timeout
must stop it, in GUIDED); reconnect; disarm.
"""

from __future__ import annotations

import json
import sys
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.autopilot import Autopilot
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, VelocityBodyYawspeed
from mavsdk.plugins.telemetry import Telemetry
from mavsdk.vehicle import Vehicle


def step(name: str, **kw: object) -> None:
    print(json.dumps({"step": name, **kw}), flush=True)


def main(url: str) -> int:
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    handle = m.add_any_connection_with_handle(url)
    system = m.first_autopilot(20.0)
    if system is None:
        step("connect", ok=False)
        return 1
    step("connect", ok=True, vehicle=Vehicle(system.vehicle_type()).name,
         autopilot=Autopilot(system.autopilot_type()).name)
    telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)
    offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
    offboard.start()                      # ArduPilot: GUIDED, setpoints renewed at 20 Hz
    step("offboard", mode=telemetry.flight_mode().name)
    action.arm()
    step("armed", armed=bool(telemetry.armed()))
    time.sleep(3.0)
    step("driving", east_m=telemetry.position_velocity_ned().position.east_m)
    m.remove_connection(handle)           # MAVSDK's setpoints stop reaching the rover
    step("link dropped")
    time.sleep(4.0)                       # guided timeout (1 s) and the deceleration
    m.add_any_connection(url)
    # A busy machine can hold MAVSDK's server back by seconds (CI: an arm acknowledged about 12 s
    # late, then no reconnection within 10 s): wait on the state, with room.
    deadline = time.monotonic() + 40.0
    while not system.is_connected() and time.monotonic() < deadline:
        time.sleep(0.1)
    step("reconnected", connected=bool(system.is_connected()))
    action.disarm()
    step("disarmed", armed=bool(telemetry.armed()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
