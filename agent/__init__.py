"""Onboard agent: one process per vehicle (vision, control, autopilot seam).

Pure core: ``types`` (the data between core and shells, the ``FormationController`` seam),
``odometry``, ``core`` (state machine and failsafes), ``fusion``, ``controller`` (gains
file + ``control/``), ``status`` (snapshot -> wire report). Shells: ``shell`` (asyncio
loop over the ``protocol.transport.Transport``), ``vision_link`` (features out, fixes in,
behind its ``VisionPort``), ``autopilot`` (``Autopilot`` protocol, MAVSDK), ``camera``
(``Camera`` protocol) and ``sim_camera`` (the simulator's camera and clock); ``cli``.
"""
