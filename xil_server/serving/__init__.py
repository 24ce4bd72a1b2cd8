"""The gRPC action service."""
