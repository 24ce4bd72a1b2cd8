"""Clients of the X-IL action service. The library needs grpc + numpy only;
``clients.sim`` adds robosuite for simulator evaluation."""

from clients.client import PolicyClient, PolicyError, Session

__all__ = ["PolicyClient", "PolicyError", "Session"]
