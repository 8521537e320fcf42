"""Alembic migrations of the job database (a package so that the wheel ships them)."""
