"""formation-gcs: CLI and orchestration (fleet, agents, transport, logging, analysis)."""

__version__ = "0.1.0"
