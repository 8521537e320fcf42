"""The web dashboard: server-rendered pages (Jinja2 + htmx) served by the same app as `/v1`."""

from __future__ import annotations

from fastapi import FastAPI


def install_dashboard(app: FastAPI) -> None:
    """Mount the dashboard's pages and its vendored static assets on `app`."""
