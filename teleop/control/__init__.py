"""Control laws with no Zenoh: eq 18 force control, the palpation routine, tracking, the watchdog."""
