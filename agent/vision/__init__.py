"""Vision: feature front end and relative-pose estimation (pure numpy cores)."""
