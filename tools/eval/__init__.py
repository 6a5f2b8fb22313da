"""Offline evaluations of the real-time pipeline's parts (not used by the daemon)."""
