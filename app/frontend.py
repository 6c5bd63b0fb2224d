"""The annotator's labelling page: ``frontend/`` served at ``/`` (index.html), the researcher's page
at ``/admin`` (admin.html) and ``/static/`` (the rest).

Plain HTML, JavaScript and CSS with no build step; the page talks to the API under ``/api``.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI, HTTPException, status
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

FRONTEND_DIR = Path(__file__).resolve().parent.parent / "frontend"


def mount_frontend(app: FastAPI, folder: Path = FRONTEND_DIR) -> None:
    """``GET /`` answers ``folder/index.html``; ``/static/<file>`` serves the files beside it."""
    app.mount("/static", StaticFiles(directory=folder, check_dir=False), name="static")

    def page(name: str, what: str) -> FileResponse:
        path = folder / name
        if not path.is_file():
            raise HTTPException(
                status.HTTP_404_NOT_FOUND,
                f"the {what} {path} is missing; run the app from a checkout of the project "
                "(pip install -e .), which has the frontend/ folder",
            )
        return FileResponse(path, media_type="text/html", headers={"Cache-Control": "no-cache"})

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return page("index.html", "labelling page")

    @app.get("/admin", include_in_schema=False)
    def admin() -> FileResponse:
        """The researcher's page: annotators, agreement, labels against pairs (asks for the admin token)."""
        return page("admin.html", "admin page")
