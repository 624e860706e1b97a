"""Telemetry: what the robot did, recorded and live, off the control thread."""
