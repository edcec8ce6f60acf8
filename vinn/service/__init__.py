"""The server: gRPC streams, the REST API, the engine that ticks the sessions."""
