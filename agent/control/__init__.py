"""Control: distributed formation law, collision avoidance, gridlock resolution (pure)."""
