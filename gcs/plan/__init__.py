"""Offline planning runs (`gcs plan`): the core offline simulator with progress, logging and plots."""
