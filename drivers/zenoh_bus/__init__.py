"""Driver package (see its README/spec)."""
