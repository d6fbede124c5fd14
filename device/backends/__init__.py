"""Device backends: the Device interface, the lazy registry, the simulated Omni, MIT-mode CAN drives, the virtual hand."""
