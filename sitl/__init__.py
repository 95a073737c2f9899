"""Vehicle backends: the ArduPilot SITL launcher and the embedded ArduCopter-compatible simulator."""
