"""Studies run offline in simulation: the paper's protocol, the observer comparison, the phantom study, demos."""
