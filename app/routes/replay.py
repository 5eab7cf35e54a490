"""``/api/replay``: replay a recorded ``telemetry.parquet`` in place of the live flight.

``POST /api/replay`` (a control action) takes the file as a multipart upload (field ``file``, at
most :data:`REPLAY_MAX_BYTES`) or as JSON ``{"path": ...}``: a path relative to the data
directory (``TETHERLAB_DATA_DIR``; absolute paths, ``..`` and links leading out of it are
refused). The lab then steps the file's rows, paused at its first row; speed, start, pause, step
and reset work, and parameter changes are refused. ``POST /api/replay/stop`` goes back to the
live flight (the default lesson, paused at t = 0). ``GET /api/replay/files`` lists the
recordings under the data directory.

This route bounds its own body (size and time): an upload is far larger than the 64 KiB every
other body is held to (:class:`app.main.BodySizeLimitMiddleware` leaves :data:`UPLOAD_PATHS` to
it).
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import AsyncGenerator
from pathlib import Path, PurePosixPath
from typing import Any, BinaryIO

from fastapi import APIRouter, Depends, Request
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from ..control import Replay
from ..lab import Lab, LabUnavailableError
from ..schemas import (
    MAX_BODY_BYTES,
    EmptyRequest,
    OrjsonResponse,
    ReplayFiles,
    ReplayPathRequest,
    State,
    error_responses,
    format_errors,
    parse_json,
    safe_text,
)
from .control import CONFLICT, refusal, run_action
from .deps import LabDep, is_json_content_type, require_token

router = APIRouter(tags=["replay"])

#: Largest upload accepted (an hour of the twin's 157 fields is about 230 MB uncompressed).
REPLAY_MAX_BYTES: int = 200 * 1024 * 1024
#: An upload must be complete this long after the request began, s.
UPLOAD_TIMEOUT_S: float = 120.0
#: Paths whose bodies this module bounds itself.
UPLOAD_PATHS: frozenset[str] = frozenset({"/api/replay"})
#: Files ``GET /api/replay/files`` lists at most.
MAX_LISTED_FILES: int = 1000
#: Length of a shown upload's name.
MAX_NAME_CHARS: int = 100

_UPLOAD_OPENAPI: dict[str, Any] = {"requestBody": {"required": True, "content": {
    "multipart/form-data": {"schema": {"type": "object", "required": ["file"], "properties": {
        "file": {"type": "string", "format": "binary",
                 "description": "a telemetry.parquet (tetherlab run, the lab's download)"}}}},
    "application/json": {"schema": ReplayPathRequest.model_json_schema(),
                         "example": {"path": "paper/telemetry.parquet"}}}}}


class BodyRefusedError(Exception):
    """The body is too large (413), too slow (408) or malformed (400)."""

    def __init__(self, status: int, loc: str, message: str) -> None:
        super().__init__(message)
        self.status, self.loc = status, loc


def _answer(status: int, loc: list[str], message: str, kind: str = "value_error"
            ) -> OrjsonResponse:
    return OrjsonResponse({"detail": [{"loc": loc, "msg": message, "type": kind}]},
                          status_code=status,
                          headers={"connection": "close"} if status in (408, 413) else None)


async def _bounded(request: Request, limit: int, deadline: float) -> AsyncGenerator[bytes, None]:
    """The body's chunks; :class:`BodyRefusedError` past ``limit`` bytes or the deadline."""
    received = 0
    stream = request.stream()
    while True:
        try:
            chunk = await asyncio.wait_for(anext(stream), max(deadline - time.monotonic(), 0.001))
        except StopAsyncIteration:
            return
        except TimeoutError:
            raise BodyRefusedError(408, "body", "body: not received within "
                                           f"{UPLOAD_TIMEOUT_S:g} s") from None
        received += len(chunk)
        if received > limit:
            raise BodyRefusedError(413, "body", f"body: larger than {limit} bytes")
        yield chunk


async def _read_small(request: Request, deadline: float) -> bytes:
    return b"".join([chunk async for chunk in _bounded(request, MAX_BODY_BYTES, deadline)])


def resolve_data_path(data_dir: Path, relative: str) -> Path:
    """The file ``relative`` names under ``data_dir``.

    Raises
    ------
    ValueError
        ``"path: ..."`` for an absolute path, ``..``, a name not ending in ``.parquet``, or a
        path that leads out of the directory (through a link); the path is never repeated.
    FileNotFoundError
        ``"path: ..."`` when there is no such file.
    """
    text = relative.replace("\\", "/")
    pure = PurePosixPath(text)
    if not text.strip() or "\x00" in text or pure.is_absolute() or (len(text) > 1 and text[1] == ":"):
        raise ValueError("path: must be a path relative to the data directory")
    if ".." in pure.parts:
        raise ValueError("path: must not contain '..'")
    if pure.suffix.lower() != ".parquet":
        raise ValueError("path: must name a .parquet file")
    root = data_dir.resolve()
    target = (root / pure).resolve()
    if not target.is_relative_to(root):
        raise ValueError("path: must stay inside the data directory")
    if not target.is_file():
        raise FileNotFoundError("path: no such .parquet file under the data directory")
    return target


def list_recordings(data_dir: Path, limit: int = MAX_LISTED_FILES) -> list[dict[str, Any]]:
    """The ``.parquet`` files under ``data_dir`` (relative paths, sizes, times), sorted."""
    root = data_dir.resolve()
    if not root.is_dir():
        return []
    found: list[dict[str, Any]] = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if not name.lower().endswith(".parquet") or name.startswith("."):
                continue
            path = Path(dirpath) / name
            try:
                if not path.resolve().is_relative_to(root):
                    continue
                info = path.stat()
            except OSError:
                continue
            found.append({"path": path.relative_to(root).as_posix(), "bytes": info.st_size,
                          "modified_s": info.st_mtime})
            if len(found) >= limit:
                return found
    return found


def _load(source: str | os.PathLike[str] | BinaryIO, name: str) -> Replay:
    """Read and check a recording (in a worker thread)."""
    from sim_core.recording import read_parquet, read_run  # pyarrow: only once a file comes

    try:
        names, rows, fields = read_parquet(source)
        if hasattr(source, "seek"):
            source.seek(0)
        run = read_run(source)
    except ValueError as exc:  # "telemetry.parquet: <which check failed>", never the content
        reason = str(exc).partition(": ")[2] or "not a readable telemetry Parquet file"
        raise ValueError(f"file: {reason}") from None
    except (OSError, KeyError, TypeError) as exc:
        raise ValueError("file: not a readable telemetry Parquet file "
                         f"({type(exc).__name__})") from None
    return Replay(names, rows, fields, name=name, run=run)


def _upload_name(upload: UploadFile) -> str:
    name = PurePosixPath((upload.filename or "").replace("\\", "/")).name
    return safe_text(name, limit=MAX_NAME_CHARS) or "upload.parquet"


def _data_dir(request: Request) -> Path:
    settings = getattr(request.app.state, "settings", None)
    return Path(getattr(settings, "data_dir", "runs"))


async def _replay_from_request(request: Request, deadline: float) -> Replay:
    """The replay the body asks for: an uploaded file or a path under the data directory."""
    ctype = request.headers.get("content-type", "")
    if is_json_content_type(ctype):
        data = parse_json(await _read_small(request, deadline))
        if not isinstance(data, dict):
            raise ValueError("body: must be a JSON object with a path")
        body = ReplayPathRequest.model_validate(data)
        path = resolve_data_path(_data_dir(request), body.path)
        return await asyncio.to_thread(_load, path,
                                       path.relative_to(_data_dir(request).resolve()).as_posix())
    if ctype.split(";", 1)[0].strip().lower() != "multipart/form-data":
        raise BodyRefusedError(415, "header", "content-type: must be multipart/form-data (a file "
                                         "field) or application/json (a path)")
    parser = MultiPartParser(request.headers, _bounded(request, REPLAY_MAX_BYTES, deadline),
                             max_files=1, max_fields=10)
    try:
        form = await parser.parse()
    except MultiPartException:
        raise BodyRefusedError(400, "body", "body: not a valid multipart form") from None
    try:
        upload = form.get("file")
        if not isinstance(upload, UploadFile):
            raise ValueError("file: missing (send the recording as the multipart field 'file')")
        return await asyncio.to_thread(_load, upload.file, _upload_name(upload))
    finally:
        await form.close()


@router.post("/replay", response_model=State,
             responses={**error_responses(400, 403, 408, 413, 415, 422, 503), **CONFLICT,
                        404: {"description": "no such file under the data directory"}},
             dependencies=[Depends(require_token)], openapi_extra=_UPLOAD_OPENAPI)
async def start_replay(request: Request, lab: LabDep) -> Any:
    """Replay a telemetry.parquet (upload field ``file``, or ``{"path"}`` under the data
    directory): the lab steps its rows from the first, paused; the schema message announces the
    file's fields. Ends a lesson."""
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > REPLAY_MAX_BYTES:
        return _answer(413, ["body"], f"body: larger than {REPLAY_MAX_BYTES} bytes", "too_large")
    deadline = time.monotonic() + UPLOAD_TIMEOUT_S
    try:
        replay = await _replay_from_request(request, deadline)
    except BodyRefusedError as exc:
        loc = ["header", "content-type"] if exc.status == 415 else [exc.loc]
        return _answer(exc.status, loc, str(exc))
    except ValidationError as exc:
        errors = [{**e, "loc": ("body", *e.get("loc", ()))} for e in exc.errors()]
        return OrjsonResponse({"detail": format_errors(errors)}, status_code=422)
    except FileNotFoundError as exc:
        return refusal(exc, 404)
    except ValueError as exc:
        return refusal(exc, 422)
    return _start(lab, replay)


def _start(lab: Lab, replay: Replay) -> Any:
    try:
        return lab.start_replay(replay)
    except LabUnavailableError as exc:
        return refusal(exc, 503, where="server")


@router.post("/replay/stop", response_model=State,
             responses={**error_responses(403, 503), **CONFLICT},
             dependencies=[Depends(require_token)])
async def stop_replay(request: Request, lab: LabDep) -> Any:
    """Back to the live flight: the default lesson, paused at t = 0 (409 when no replay runs)."""
    return await run_action(request, EmptyRequest, lambda _: lab.stop_replay(),
                            optional=True)


@router.get("/replay/files", response_model=ReplayFiles, responses=error_responses(403))
async def replay_files(request: Request) -> Any:
    """The ``.parquet`` recordings under the data directory (paths relative to it)."""
    return {"files": await asyncio.to_thread(list_recordings, _data_dir(request))}
