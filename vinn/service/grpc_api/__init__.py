"""The gRPC API: the Motion service and the key check in front of it."""
from .keys import KeyInterceptor
from .service import MotionService

__all__ = ["KeyInterceptor", "MotionService"]
