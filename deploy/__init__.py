"""Deployment: mission files, the `swarmsight` CLI, launcher, bandwidth profiler."""
