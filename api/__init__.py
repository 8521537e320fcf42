"""The HTTP API of the tuning service (FastAPI): `create_app(settings=None, store=None)`."""

from api.app import create_app

__all__ = ["create_app"]
