"""Simulated fleets that outlive one command: `gcs sitl up/status/down` (supervisor) and the smoke test."""
