"""Database layer: typed ORM tables, sessions, and Alembic migrations shipped with the package."""

from service.db.session import Database

__all__ = ["Database"]
