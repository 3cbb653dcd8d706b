"""File helpers below every layer: atomic outputs."""
