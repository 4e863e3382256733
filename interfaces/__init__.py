"""interfaces: the contract between processes (messages, keys, sessions, scenarios, MAVLink, MCAP)."""
