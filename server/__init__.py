"""The gRPC planning service around ``compdiffuser.Planner``: ``python -m server``.

Modules: ``settings`` (pydantic settings, flags and env vars), ``app`` (lifecycle), ``servicer`` (RPC
handlers), ``batching`` (admission queue and dynamic batching), ``repository`` (model loading and hot
reload), ``metrics`` (Prometheus), ``auth`` (bearer tokens), ``errors`` (status-code mapping), ``logs``.
"""
