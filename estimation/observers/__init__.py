"""Observers of velocity and contact force from joint positions and torques: the interface and Cartesian maps, FTO/ESO, Kalman filters, momentum observer, model-free differentiator."""
