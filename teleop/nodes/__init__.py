"""Processes: master, slave, operator, router, their lifecycle, the zone worker, the launcher. Zenoh wiring only."""
