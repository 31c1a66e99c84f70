"""Deployment: the ``swarmsight`` CLI, the launcher, the bandwidth profiler, the run report
(evaluation against the simulator's truth) and the ``swarmsight mission`` checker. The only
runtime package that may import all the others."""
