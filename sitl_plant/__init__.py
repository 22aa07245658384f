"""Bundled quadrotor plant standing in for an autopilot and airframe (physics in ``physics``)."""
