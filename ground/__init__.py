"""Ground station: gain design, mission state machine, reports."""
