"""The annotator's labelling page: ``frontend/`` served at ``/`` (index.html) and ``/static/`` (the rest).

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

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        page = folder / "index.html"
        if not page.is_file():
            raise HTTPException(
                status.HTTP_404_NOT_FOUND,
                f"the labelling page {page} is missing; run the app from a checkout of the project "
                "(pip install -e .), which has the frontend/ folder",
            )
        return FileResponse(page, media_type="text/html", headers={"Cache-Control": "no-cache"})
