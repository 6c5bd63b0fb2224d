"""Environments of the DIPPER tasks, registered with gymnasium on import."""
