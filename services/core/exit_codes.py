"""The exit codes of every lbcs command and service (one list; ``lbcs --help`` imports nothing heavier)."""

EXIT_OK = 0           # the command did what was asked (a mission: it succeeded)
EXIT_FAILED = 1       # it ran and failed (a mission failed or did not converge, a service died)
EXIT_USAGE = 2        # bad arguments or input, refused before anything started
EXIT_INTERRUPTED = 130  # stopped by SIGINT/SIGTERM (128 + SIGINT, as shells report it)
