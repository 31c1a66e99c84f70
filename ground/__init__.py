"""The ground station: the offline gain design (``gains``), the pure mission state machine
(``mission_core``), its Zenoh shell (``station``) and the ``swarmsight ground`` CLI (``cli``).
It imports ``protocol`` only and never sees the simulator's truth."""
