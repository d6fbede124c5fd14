"""The Omni's kinematics and dynamic models: the RobotModel interface, the paper's Appendix A model, the Pinocchio rigid-body model, choosing a model by name."""
