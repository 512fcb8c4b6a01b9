"""Interop with the offline-RL ecosystem (optional extras)."""
