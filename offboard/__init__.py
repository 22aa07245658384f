"""ANESO offboard controller for PX4 and ArduPilot (see README.md)."""

__version__ = "0.1.0"
