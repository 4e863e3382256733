"""The plant side: the one plant interface (port), its driver, and the simulated swarm backend."""
