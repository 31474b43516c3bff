"""The shared contract: request and response bodies, limits, errors and their field paths, proto conversion."""
