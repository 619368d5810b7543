"""Error type of the procedural package."""


class ProceduralError(ValueError):
    """Bad input to a procedural generator (one-line, user-facing message)."""
