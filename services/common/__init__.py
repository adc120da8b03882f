"""Shared gRPC server helpers: health, reflection, metrics, message limits, graceful shutdown, error mapping."""
