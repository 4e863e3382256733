"""``lbcs up``: the launcher, the supervisor that runs and restarts the services, the secure profile."""
