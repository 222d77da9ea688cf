"""A PX4 mimic: the multicopter control cascade, the commander's modes and PX4's parameters."""
