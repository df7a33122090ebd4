"""Sampler plugins (one per module, registered on import)."""
