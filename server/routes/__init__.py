"""The REST and WebSocket routes under /api/v1, one router per resource; server/app.py assembles them."""
