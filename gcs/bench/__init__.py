"""Benchmarks that print figures (`gcs bench ...`); nothing here is imported by the flying code."""
