"""HTTP and WebSocket API of the study server, one router module per domain."""
