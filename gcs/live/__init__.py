"""The live run: orchestrator, one DMPC agent per vehicle, the prediction exchange (UDP) and its wire format."""
