"""REST and WebSocket routes of the server, one module per topic."""
