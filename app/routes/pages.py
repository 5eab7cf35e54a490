"""The dashboard page at ``/`` and the plotly.js bundle of the installed plotly package."""

from __future__ import annotations

import importlib.resources
from functools import lru_cache
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

router = APIRouter(include_in_schema=False)

#: The repository's ``static/`` directory (the dashboard).
STATIC_DIR: Path = Path(__file__).resolve().parent.parent.parent / "static"


@lru_cache(maxsize=1)
def plotly_js_path() -> Path | None:
    """``plotly/package_data/plotly.min.js`` of the installed plotly package (never a CDN)."""
    try:
        path = Path(str(importlib.resources.files("plotly") / "package_data" / "plotly.min.js"))
    except ModuleNotFoundError:
        return None
    return path if path.is_file() else None


@router.get("/")
async def index() -> FileResponse:
    """``static/index.html``."""
    page = STATIC_DIR / "index.html"
    if not page.is_file():
        raise HTTPException(status_code=404, detail="static/index.html: not found")
    return FileResponse(page, media_type="text/html; charset=utf-8",
                        headers={"Cache-Control": "no-cache"})


@router.get("/vendor/plotly.min.js")
async def plotly_js() -> FileResponse:
    """The plotly.js bundle shipped inside the plotly Python package."""
    path = plotly_js_path()
    if path is None:
        raise HTTPException(status_code=404, detail="plotly.min.js: plotly is not installed")
    return FileResponse(path, media_type="text/javascript; charset=utf-8",
                        headers={"Cache-Control": "public, max-age=86400"})
