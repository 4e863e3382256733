"""The service names by which peers know a role on the bus (liveliness ``alive/<service>/...``).

The plant side runs as ``plant`` (the simulated swarm, or any ``lbcs plant --backend``) or as
``bridge`` (the MAVLink backend, ``lbcs bridge``); the controller and the mission watch these
to learn that the vehicles went away.
"""

from __future__ import annotations

PLANT_SERVICES = ("plant", "bridge")
