"""What every service shares: the Service lifecycle, clocks and timing, exit codes, input checks."""
