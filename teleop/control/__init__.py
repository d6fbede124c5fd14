"""Control laws with no Zenoh: eq 18 force control, the palpation routine, the tracking law, the watchdog and the slave's mode machine (docs/method.md, eq 18)."""
