"""Onboard agent: one process per vehicle (vision, control, autopilot seam)."""
