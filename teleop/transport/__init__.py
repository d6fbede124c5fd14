"""The wire: protocol (key expressions, binary codec), Zenoh sessions, loop timing, JSON queries and replies."""
