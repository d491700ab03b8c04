"""The bus: zenoh sessions, their configuration and credentials, the access rules by role, the
in-process loopback for fast tests, and what a node holds while its session is open (lifeline, CPU
wake-latency request)."""
