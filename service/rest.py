"""The REST API (FastAPI): whole clips as BVH files, models, skeleton, health, metrics."""
from __future__ import annotations

import asyncio
import io
import json
import math
import time
import zipfile
from typing import Literal

from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from model.bvh import format_bvh
from model.checkpoint import TrainedModel
from model.config import ControllerConfig
from model.config import GESTURES, MAX_GESTURE_SECONDS
from model.synthesis import CLIP, ClipSpec, Generation, clip_frames, clip_motion, path_seconds, validate

from .messages import model_summary, skeleton_summary
from .runtime import Runtime


class ClipRequest(BaseModel):
    """One clip. Positions in metres, angles in degrees; 60 frames per second."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    seconds: float | None = Field(None, gt=0, description="length in seconds (or give frames); "
                                  "neither: 10 s, or with a path until the avatar has stopped at its end")
    frames: int | None = Field(None, ge=1, description="length in frames (or give seconds)")
    gait: Literal["stand", "walk", "run"] | None = None
    speed: float | None = Field(None, ge=0, le=ControllerConfig().max_speed, description="m/s; picks and blends the gait")
    turn: float = Field(0.0, ge=-CLIP.max_turn, le=CLIP.max_turn, description="degrees per second")
    path: list[tuple[float, float]] | None = Field(None, min_length=1, max_length=1000,
                                                    description="[x, z] waypoints in metres")
    style: str = "normal"
    seed: int = Field(0, ge=0, le=2**64 - 1)
    sampling: Literal["frame", "step", "smooth"] = "step"
    model: str | None = None
    foot_ik: bool = True
    gesture: Literal[tuple(GESTURES)] | None = Field(None, description="raise or wave a hand while standing")
    gesture_start: float = Field(1.0, ge=0, le=600, description="seconds into the clip")
    gesture_seconds: float = Field(3.0, gt=0, le=MAX_GESTURE_SECONDS, description="then back to idle")
    count: int = Field(1, ge=1, description="this many clips, seeds seed, seed+1, ... (zip)")

    @model_validator(mode="after")
    def _one_length(self):
        if self.seconds is not None and self.frames is not None:
            raise ValueError("give seconds or frames, not both")
        return self


class ClipBatch(BaseModel):
    model_config = ConfigDict(extra="forbid")
    clips: list[ClipRequest] = Field(min_length=1)


def _json_safe(v):
    """A value for a JSON error body, which has no NaN or infinity: those as text."""
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


async def _body(request: Request, limit: int) -> bytes:
    """The request's body, refused with 413 past `limit` bytes before more of it is read
    (uvicorn itself reads any size into memory)."""
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"request body of {int(declared)} bytes is larger than the limit of {limit}")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise HTTPException(413, f"request body is larger than the limit of {limit} bytes")
    return bytes(body)


def _model(rt: Runtime, name: str | None) -> TrainedModel:
    try:
        return rt.model(name or "")
    except KeyError as e:
        raise HTTPException(422, str(e.args[0])) from None


def _specs(rt: Runtime, req: ClipRequest) -> tuple[TrainedModel, list[ClipSpec]]:
    """A request's clips (count of them, seeds seed, seed+1, ...), all checked before any work."""
    cfg, model = rt.cfg, _model(rt, req.model)
    fps = model.features.fps
    open_ended = req.path is not None and req.seconds is None and req.frames is None
    seconds = req.seconds if req.seconds is not None else clip_frames(None, req.frames, fps) / fps
    if seconds > cfg.max_clip_seconds:  # before frames are counted: 1e308 s has no frame count
        raise HTTPException(422, f"clip of {seconds:g} s is longer than the limit of {cfg.max_clip_seconds:g} s")
    frames = None if open_ended else clip_frames(req.seconds, req.frames, fps)
    base = dict(frames=frames, gait=req.gait, speed=req.speed, turn=req.turn,
                path=[tuple(p) for p in req.path] if req.path else None, style=req.style,
                sampling=req.sampling, foot_ik=req.foot_ik, gesture=req.gesture,
                gesture_start=req.gesture_start, gesture_seconds=req.gesture_seconds,
                max_frames=round(cfg.max_clip_seconds * fps))
    specs = [ClipSpec(seed=req.seed + k, **base) for k in range(req.count)]
    for sp in specs:
        try:
            validate(sp, model, max_frames=round(cfg.max_clip_seconds * fps))
        except ValueError as e:
            raise HTTPException(422, str(e)) from None
    return model, specs


def _plan(rt: Runtime, reqs: list[ClipRequest]) -> tuple[TrainedModel, list[ClipSpec]]:
    """A request's clips, refused before any work if they are too many or too long together."""
    cfg, count = rt.cfg, sum(r.count for r in reqs)
    if count > cfg.max_clips_per_request:  # before any spec is made: a count may be 10**30
        raise HTTPException(422, f"{count} clips asked for; at most {cfg.max_clips_per_request} per request")
    jobs = [_specs(rt, r) for r in reqs]
    specs = [s for _, ss in jobs for s in ss]
    if len({m.name for m, _ in jobs}) > 1:
        raise HTTPException(422, "all clips of one request must use the same model")
    model = jobs[0][0]
    fps = model.features.fps
    seconds = sum(s.frames / fps if s.frames is not None else min(path_seconds(s, model), cfg.max_clip_seconds)
                  for s in specs)
    if seconds > cfg.max_request_clip_seconds:
        raise HTTPException(422, f"{seconds:g} s of clips asked for; at most {cfg.max_request_clip_seconds:g} s "
                                 f"per request (send several requests)")
    return model, specs


async def _generate(rt: Runtime, model: TrainedModel, specs: list[ClipSpec]) -> list[str]:
    """All clips of a request in one batch, as BVH texts: on the compute thread, a few frames
    at a time, so that the streams' ticks run in between."""
    loop = asyncio.get_running_loop()
    run = lambda fn, *args: loop.run_in_executor(rt.compute, fn, *args)
    gen = await run(Generation, model, specs, rt.cfg.controller())
    while not gen.done:
        await run(gen.step, rt.cfg.clip_step_frames)
    clips = await run(gen.clips)
    return [await run(lambda i=i, c=c: format_bvh(clip_motion(model, c, name=f"clip_{i}")))
            for i, c in enumerate(clips)]


def _attachment(texts: list[str], specs: list[ClipSpec]) -> Response:
    """One clip as a BVH file, several as a zip of them: made off the event loop (64 clips of
    10 s are 25 MB of text), at the fastest deflate level (a seventh of the default's time
    for 8 % more bytes)."""
    if len(texts) == 1:
        return Response(texts[0], media_type="application/octet-stream",
                        headers={"Content-Disposition": 'attachment; filename="clip.bvh"'})
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for i, (t, s) in enumerate(zip(texts, specs)):
            z.writestr(f"clip_{i:03d}_seed{s.seed}.bvh", t)
    return Response(buf.getvalue(), media_type="application/zip",
                    headers={"Content-Disposition": 'attachment; filename="clips.zip"'})


def create_app(rt: Runtime) -> FastAPI:
    app = FastAPI(title="VINN motion service", version="1.0",
                  description="Locomotion synthesis with variational interpolating neural networks.")
    metrics = rt.metrics
    # requests generating at once; more wait their turn (each holds its clips in memory)
    slots = asyncio.Semaphore(rt.cfg.clip_requests_at_once)

    @app.post("/clips", summary="Generate clips as BVH (a zip for several)",
              openapi_extra={"requestBody": {"required": True, "content": {"application/json": {"schema": {
                  "oneOf": [ClipRequest.model_json_schema(), ClipBatch.model_json_schema()]}}}}},
              responses={200: {"content": {"application/octet-stream": {}, "application/zip": {}}}})
    async def clips(request: Request):
        """One clip spec, or {"clips": [spec, ...]}; `count` > 1 or a list returns a zip."""
        try:
            data = json.loads(await _body(request, rt.cfg.max_message_bytes))
        except ValueError:
            raise RequestValidationError([{"type": "json_invalid", "loc": ("body",), "msg": "body is not valid JSON",
                                           "input": None}]) from None
        kind = ClipBatch if isinstance(data, dict) and "clips" in data else ClipRequest
        try:
            body = kind.model_validate(data)
        except ValidationError as e:
            metrics.clips.labels("422").inc()
            raise RequestValidationError([{**_json_safe(err), "loc": ("body", *err["loc"])}
                                          for err in e.errors(include_url=False)]) from None
        t0 = time.perf_counter()
        try:
            model, specs = _plan(rt, body.clips if isinstance(body, ClipBatch) else [body])
        except HTTPException as e:
            metrics.clips.labels(str(e.status_code)).inc()
            raise
        async with slots:
            texts = await _generate(rt, model, specs)
            response = await asyncio.to_thread(_attachment, texts, specs)
        metrics.clip_seconds.observe(time.perf_counter() - t0)
        metrics.clips.labels("200").inc()
        return response

    @app.get("/models")
    async def models():
        return {"default": rt.default, "models": [model_summary(m, rt.default) for m in rt.models.values()]}

    @app.get("/skeleton")
    async def skeleton(model: str | None = Query(None)):
        return {**skeleton_summary(_model(rt, model)), "units": "metres"}

    @app.get("/healthz")
    async def healthz():
        return {"status": "alive"}

    @app.get("/readyz")
    async def readyz():
        if rt.ready and not rt.draining:
            return {"status": "ready", "models": list(rt.models)}
        return JSONResponse({"status": "draining" if rt.draining else "starting"}, status_code=503)

    @app.get("/metrics")
    async def prometheus():
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    return app
