"""The student agent: Beta decoding, waypoint PID controllers and TCP's situation-based fusion.

``dtcp_bench.policy.agent:TCPAgent`` is the entry point of ``agents/tcp.toml`` and ``agents/dtcp.toml``;
``dtcp_bench.policy.wrapper:AgentWrapper`` drives RouteDrive with any agent inside a user's own loop.
The controllers (:mod:`.controllers`) need no torch; this package imports nothing heavy on its own.
"""
