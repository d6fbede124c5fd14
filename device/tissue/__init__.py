"""Tissue for the simulator: material laws and the contact, the material library, the measured phantom curves, the session phantoms."""
