"""The transports over the engine: FastAPI app, gRPC servicer, server, inference core, auth, metrics."""
