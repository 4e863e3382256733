"""sim_plant: car-like vehicles, RK4 integration, offline simulators, MAVLink rover simulator."""
