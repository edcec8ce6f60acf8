"""The REST API: create_app builds it, Gate stands in front of it."""
from .app import create_app
from .gate import Gate

__all__ = ["Gate", "create_app"]
