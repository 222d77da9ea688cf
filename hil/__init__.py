"""Loop harnesses: SITL demo, hardware-in-the-loop and timing checks."""
