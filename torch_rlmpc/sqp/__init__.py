"""The optimiser layer (placeholder docstring)."""
