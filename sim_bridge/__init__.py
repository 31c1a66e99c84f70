"""Embedded simulator: quadrotor dynamics, PX4-compatible MAVLink, rendered cameras."""
