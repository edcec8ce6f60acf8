"""The REST API (FastAPI): whole clips as BVH files, models, skeleton, health, metrics.

Its OpenAPI document is the contract: the clip request's schema carries the limits and
the cross-field rules the server enforces (built from this server's settings and models),
and every refusal has one shape, `{"detail": [{"loc", "msg", "type"}]}`, naming the field.
"""
import asyncio
import json
import logging
import time
from pathlib import Path
from typing import Annotated, Literal

from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response
from fastapi_offline import FastAPIOffline
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator
from starlette.background import BackgroundTask
from starlette.exceptions import HTTPException as StarletteHTTPException

from vinn.nets.checkpoint import TrainedModel
from vinn.config import GESTURES, MAX_GESTURE_SECONDS, Sampling
from vinn.runtime.export import FORMATS, Output, available_formats
from vinn.motion.gltf import MAX_JOINTS, MAX_NODES
from vinn.runtime.retarget import UNITS_PER_METRE, RetargetError
from vinn.runtime.requests import RequestError
from vinn.runtime.synthesis import CLIP, ClipSpec, clip_frames, max_frames_of, validate

from .admission import LimitReached
from .auth import ANONYMOUS, ONE_KEY, PROBES, Client
from .clip_worker import ClipFailed
from .messages import model_summary, skeleton_summary
from .rig_reader import RigReadError
from .runtime import Runtime
from .skeletons import QuotaReached

Loc = tuple[str | int, ...]
_integral = BeforeValidator(lambda v: int(v) if isinstance(v, float) and v.is_integer() else v)


def whole(lo: int, hi: int):
    """JSON Schema's integer in [lo, hi]: 3 and 3.0 alike (requests are parsed strictly:
    no "3", no true)."""
    return Annotated[int, Field(ge=lo, le=hi), _integral]
access = logging.getLogger("vinn.http")


class Refusal(Exception):
    """A 4xx (or 5xx) answer in the one error shape."""

    def __init__(self, status: int, msg: str, loc: Loc = ("body",), kind: str = "value_error",
                 headers: dict | None = None):
        super().__init__(msg)
        self.status, self.msg, self.loc, self.kind, self.headers = status, msg, loc, kind, headers


class ErrorItem(BaseModel):
    loc: list[str | int] = Field(description="where: body, query or header, then the field")
    msg: str
    type: str


class ErrorBody(BaseModel):
    detail: list[ErrorItem]


def _error(status: int, items: list[dict], headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"detail": items}, status_code=status, headers=headers)


MAX_MESSAGE_CHARS = 2000  # an error's text: it may quote what the client sent


def _item(loc, msg: str, kind: str) -> dict:
    msg = msg if len(msg) <= MAX_MESSAGE_CHARS else msg[:MAX_MESSAGE_CHARS] + " ..."
    return {"loc": [str(x)[:200] if not isinstance(x, int) else x for x in loc][:16], "msg": msg, "type": kind}


# ---------------------------------------------------------------- the clip request, as served

def clip_models(cfg, models: dict[str, TrainedModel]) -> tuple[type[BaseModel], type[BaseModel], type[BaseModel]]:
    """ClipRequest, ClipItem and ClipBatch with this server's limits, styles and models in
    their fields: what the schema allows is what the server takes."""
    fps = min(m.features.fps for m in models.values())
    styles = tuple(sorted(set.intersection(*(set(m.features.styles) for m in models.values()))))
    gaits = tuple(g for g in next(iter(models.values())).features.gaits
                  if all(g in m.features.gaits for m in models.values()))
    default_style = next(iter(models.values())).features.default_style
    ctl = cfg.controller()
    max_speed = min(m.speed_limit(ctl.max_speed) for m in models.values())
    gestures = tuple(GESTURES) if all(m.features.gestures for m in models.values()) else ()
    max_frames = round(cfg.max_clip_seconds * fps)
    total = (f"at most {cfg.max_request_seconds:g} s of motion in all (max_request_seconds; an open-ended path "
             "clip counts at twice its walking time), else 422")
    reach = ctl.max_position
    coord = Annotated[float, Field(ge=-reach, le=reach)]
    rules = {"allOf": [  # the cross-field rules of vinn.runtime.synthesis.validate, as JSON Schema
        {"not": {"required": ["seconds", "frames"],
                 "properties": {"seconds": {"type": "number"}, "frames": {"type": "integer"}}}},
        {"if": {"required": ["gait"], "properties": {"gait": {"const": "stand"}}},
         "then": {"properties": {"speed": {"anyOf": [{"const": 0}, {"type": "null"}]}},
                  "not": {"required": ["path"], "properties": {"path": {"type": "array"}}}}},
        {"if": {"required": ["path"], "properties": {"path": {"type": "array"}}},
         "then": {"properties": {"turn": {"const": 0}}}},
        {"if": {"required": ["goal"], "properties": {"goal": {"type": "array"}}},
         "then": {"properties": {"turn": {"const": 0}, "gait": {"not": {"const": "stand"}}},
                  "not": {"required": ["path"], "properties": {"path": {"type": "array"}}}}},
        {"if": {"required": ["gesture"], "properties": {"gesture": {"type": "string", "not": {"const": "none"}}}},
         "then": {"properties": {"gait": {"anyOf": [{"const": "stand"}, {"type": "null"}]},
                                 "speed": {"anyOf": [{"const": 0}, {"type": "null"}]}, "turn": {"const": 0}},
                  "not": {"anyOf": [{"required": ["path"], "properties": {"path": {"type": "array"}}},
                                    {"required": ["goal"], "properties": {"goal": {"type": "array"}}}]}}},
        {"if": {"required": ["goal_facing"], "properties": {"goal_facing": {"type": "number"}}},
         "then": {"anyOf": [{"required": ["goal"], "properties": {"goal": {"type": "array"}}},
                            {"required": ["path"], "properties": {"path": {"type": "array"}}}]}}]}

    class ClipItem(BaseModel):
        """One clip. Positions in metres, angles in degrees; 60 frames per second."""

        model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra=rules)

        seconds: float | None = Field(None, gt=0, le=cfg.max_clip_seconds,
                                      description="length in seconds (or give frames); neither: "
                                                  f"{min(CLIP.default_seconds, cfg.max_clip_seconds):g} s, "
                                                  "or with a path until the avatar has stopped at its end")
        frames: whole(1, max_frames) | None = Field(None, description="length in frames (or give seconds)")
        gait: Literal[gaits] | None = None
        speed: float | None = Field(None, ge=0, le=max_speed, description="m/s; picks and blends the gait")
        turn: float = Field(0.0, ge=-CLIP.max_turn, le=CLIP.max_turn, description="degrees per second")
        path: list[tuple[coord, coord]] | None = Field(None, min_length=1, max_length=1000,
                                                       description="[x, z] waypoints in metres; the avatar "
                                                                   "slows down in time and stops at the last")
        goal: tuple[coord, coord] | None = Field(None, description="[x, z] in metres: walk there and stop "
                                                                   "(a path of one waypoint)")
        goal_facing: float | None = Field(None, ge=-360, le=360, description="degrees: the heading to end in "
                                                                             "at the goal or the path's end")
        heading: float = Field(0.0, ge=-360, le=360, description="degrees, 0 is +z: the direction of travel")
        facing: float | None = Field(None, ge=-360, le=360, description="degrees: the body's facing while it "
                                                                       "moves (heading + 180: backwards); "
                                                                       "left out: where it goes")
        style: Literal[styles] = default_style
        seed: whole(0, 2**64 - 1) = Field(0, description="the clips of a count take seed, seed+1, ... "
                                                                "(modulo 2**64)")
        sampling: Literal[tuple(v.value for v in Sampling)] = Sampling(ctl.sampling).value
        foot_ik: bool = True
        gesture: (Literal[gestures] if gestures else None) | None = Field(
            None, description="a gesture, made standing (not with a gait, speed, path or goal)")
        gesture_start: float = Field(1.0, ge=0, le=cfg.max_clip_seconds, description="seconds into the clip")
        gesture_seconds: float = Field(3.0, gt=0, le=MAX_GESTURE_SECONDS, description="then back to idle")

        @model_validator(mode="after")
        def _one_length(self):
            if self.seconds is not None and self.frames is not None:
                raise ValueError("give seconds or frames, not both")
            if self.goal is not None and self.path is not None:
                raise ValueError("give a goal or a path, not both")
            return self

    rig_field = Field(None, min_length=1, max_length=64, description="a rig's id (POST /skeletons): the clip "
                                                                    "in its hierarchy, names, channels and units")
    formats = available_formats()
    format_field = Field("bvh", description="bvh; glb: binary glTF 2.0 (a skin and its animation); usda, usd or "
                                            "usdz: USD (UsdSkel, metres, Y up), where the server has usd-core")

    class ClipRequest(ClipItem):
        """One clip spec, or `count` of them (a zip), seeds seed, seed+1, ..."""

        model: Literal[tuple(models)] | None = Field(None, description="a served model; the default if left out")
        count: whole(1, cfg.max_clips_per_request) = Field(1, description=f"this many clips (a zip); {total}")
        skeleton: str | None = rig_field
        format: Literal[formats] = format_field

    class ClipBatch(BaseModel):
        """Several clips of one model, a zip."""

        model_config = ConfigDict(extra="forbid")
        model: Literal[tuple(models)] | None = None
        clips: list[ClipItem] = Field(min_length=1, max_length=cfg.max_clips_per_request, description=total)
        skeleton: str | None = rig_field
        format: Literal[formats] = format_field

    return ClipRequest, ClipItem, ClipBatch


def _specs(rt: Runtime, model: TrainedModel, item, seeds: list[int]) -> list[ClipSpec]:
    """A clip item's specs, one per seed, checked as vinn.runtime.synthesis checks them."""
    cfg, fps = rt.cfg, model.features.fps
    path = [tuple(item.goal)] if item.goal is not None else [tuple(p) for p in item.path] if item.path else None
    open_ended = path is not None and item.seconds is None and item.frames is None
    seconds = item.seconds if item.seconds is not None or item.frames is not None else \
        min(CLIP.default_seconds, cfg.max_clip_seconds)
    frames = None if open_ended else clip_frames(seconds, item.frames, fps)
    max_frames = round(cfg.max_clip_seconds * fps)
    base = dict(frames=frames, gait=item.gait, speed=item.speed, turn=item.turn,
                path=path, style=item.style, heading=item.heading, facing=item.facing,
                goal_facing=item.goal_facing,
                sampling=item.sampling, foot_ik=item.foot_ik, gesture=item.gesture,
                gesture_start=item.gesture_start, gesture_seconds=item.gesture_seconds, max_frames=max_frames)
    specs = [ClipSpec(seed=s, **base) for s in seeds]
    try:
        validate(specs[0], model, max_frames=max_frames, cfg=cfg.controller())
    except RequestError as e:
        raise Refusal(422, str(e), ("body", e.field)) from None
    return specs


def _output(rt: Runtime, body) -> Output:
    """The clips' format and rig, the rig checked to exist."""
    if body.skeleton is None:
        return Output(body.format)
    try:
        return rt.skeletons.get(body.skeleton).output(body.format)
    except KeyError as e:
        raise Refusal(404, str(e.args[0]), ("body", "skeleton"), "not_found") from None


async def _rig_upload(request: Request, limit: int, timeout: float) -> list[bytes]:
    """A rig file, in pieces: the raw body, or a multipart form's `file` field (curl -F file=@rig.bvh)."""
    raw = await _chunks(request, limit, timeout, json_only=False)
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind != "multipart/form-data":
        return raw
    from starlette.datastructures import UploadFile
    from starlette.formparsers import MultiPartException, MultiPartParser

    class InMemory(MultiPartParser):
        spool_max_size = limit + 1  # the form's file stays in memory (it is at most `limit`): no temporary files

    async def stream():
        for chunk in raw:
            yield chunk
    try:
        form = await InMemory(request.headers, stream(), max_part_size=limit).parse()
    except MultiPartException as e:
        raise Refusal(422, f"a broken form: {e.message}", ("body",), "bad_form") from None
    try:
        f = form.get("file")
        if not isinstance(f, UploadFile):
            raise Refusal(415, "the form needs the rig as its `file` field", ("body", "file"), "unsupported_media_type")
        return [await f.read()]
    finally:
        await form.close()


MAX_MAPPING_CHARS = 4000  # POST /skeletons' mapping, in the URL
RIG_BODY = ("A rig file of at most {limit} bytes, as the body or a form's `file` field: BVH (text starting with "
            "HIERARCHY; its first frame is the rest pose), glTF 2.0 JSON with embedded buffers, or GLB; at most "
            "{joints} joints, a glTF at most {nodes} nodes. Any other bytes are refused with 422 saying so.")


def _mapping(text: str | None) -> dict[str, str] | None:
    if text is None:
        return None
    try:
        m = json.loads(text)
    except json.JSONDecodeError as e:
        raise Refusal(422, f"mapping is not JSON: {e}", ("query", "mapping"), "json_invalid") from None
    if not isinstance(m, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in m.items()):
        raise Refusal(422, 'mapping must be {"rig joint": "model joint", ...}', ("query", "mapping"), "type_error")
    return m


def _plan(rt: Runtime, body) -> tuple[TrainedModel, list[ClipSpec]]:
    model = rt.model(body.model or "")
    if hasattr(body, "clips"):
        specs = [s for c in body.clips for s in _specs(rt, model, c, [c.seed])]
    else:
        specs = _specs(rt, model, body, [(body.seed + k) % 2**64 for k in range(body.count)])
    _within_budget(specs, model, rt.cfg.max_request_seconds)
    return model, specs


def _within_budget(specs: list[ClipSpec], model: TrainedModel, budget: float) -> None:
    """A request's clips together within max_request_seconds of motion (an open-ended path
    clip counts at the most it may take): a sum JSON Schema cannot state, so it is checked here."""
    total = sum(s.frames if s.frames is not None else max_frames_of(s, model) for s in specs) / model.features.fps
    if total > budget + 1e-9:
        raise Refusal(422, f"the request asks for {total:g} s of motion in all, more than max_request_seconds "
                           f"({budget:g} s); send its clips as several requests", ("body",), "too_much_motion")


async def _chunks(request: Request, limit: int, timeout: float, json_only: bool = True) -> list[bytes]:
    """The request's body as it came, in pieces: 415 unless it says it is JSON (where
    json_only), 413 past `limit` bytes before more of it is read, 408 if it takes longer
    than `timeout` to come. Kept in pieces: a megabytes-long body copied into one object
    on the event loop faults in fresh memory there, and the real-time streams wait for it."""
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if json_only and kind != "application/json":
        raise Refusal(415, f"the body must be JSON (Content-Type: application/json), got {kind or 'none'}",
                      ("header", "content-type"), "unsupported_media_type")
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise Refusal(413, f"request body of {int(declared)} bytes is larger than the limit of {limit}",
                      ("body",), "too_large")
    chunks: list[bytes] = []
    size = 0

    async def read():
        nonlocal size
        async for chunk in request.stream():
            chunks.append(chunk)
            size += len(chunk)
            if size > limit:
                raise Refusal(413, f"request body is larger than the limit of {limit} bytes", ("body",), "too_large")
    try:
        await asyncio.wait_for(read(), timeout)
    except TimeoutError:
        raise Refusal(408, f"the body did not arrive within {timeout:g} s", ("body",), "timeout") from None
    return chunks


async def _body(request: Request, limit: int, timeout: float) -> bytes:
    """The request's JSON body (see _chunks), in one piece for the parser."""
    return b"".join(await _chunks(request, limit, timeout))


def _parse(raw: bytes, ClipRequest, ClipBatch):
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError) as e:  # 100,000 '[' nest deeper than the parser goes
        raise Refusal(422, f"body is not valid JSON: {str(e)[:100] or type(e).__name__}", ("body",),
                      "json_invalid") from None
    kind = ClipBatch if isinstance(data, dict) and "clips" in data else ClipRequest
    try:  # strictly, as JSON: false is no number, "3" no count
        return kind.model_validate_json(raw, strict=True)
    except (ValidationError, RecursionError) as e:
        errors = e.errors(include_url=False) if isinstance(e, ValidationError) else [
            {"loc": (), "msg": "body is nested too deeply", "type": "json_invalid"}]
        raise RequestValidationError([{**err, "loc": ("body", *err["loc"])} for err in errors]) from None


# ---------------------------------------------------------------- responses of the other routes

class Health(BaseModel):
    status: Literal["alive", "ready", "draining", "starting"]
    models: list[str] | None = None


class Skeleton(BaseModel):
    model: str
    joint_names: list[str]
    parents: list[int]
    offsets: list[list[float]] = Field(description="from the parent, metres; the root's is zero (frames carry it)")
    fps: float
    foot_contacts: list[str]
    units: Literal["metres"]
    end_sites: dict[str, list[float]] = Field(description="each leaf's bone end from the leaf, as in the BVH files")


class ModelInfo(BaseModel):
    name: str
    kind: str
    variational_layers: list[int]
    styles: list[str]
    gaits: list[str]
    fps: float
    licence: str
    is_default: bool
    epochs_trained: int | None
    max_speed: float
    gestures: list[str]
    natural_walk: dict[str, float]
    natural_run: dict[str, float]
    lod_group: str = Field(description="the models a live avatar of this one can move between (levels of detail)")
    mflop_per_frame: float = Field(description="the network's cost per avatar-frame")


class SkeletonInfo(BaseModel):
    id: str
    name: str
    joints: list[str]
    parents: list[int]
    mapping: dict[str, str] = Field(description="rig joint -> model joint; the rest keep their rest pose")
    unmapped: list[str]
    bvh_names: dict[str, str] = Field(description="rig joint -> its name in the BVH written for the rig, for the "
                                                  "names BVH cannot carry (white space, braces, other characters "
                                                  "than A-Z a-z 0-9 _ : . -)")
    scale: float = Field(description="rig units per model unit (the ratio of leg lengths)")


class Models(BaseModel):
    default: str
    models: list[ModelInfo]


ERRORS = {s: {"model": ErrorBody, "description": d} for s, d in (
    (401, "no valid API key (Authorization: Bearer KEY)"), (422, "a field is out of range or contradicts another"))}
CLIP_ERRORS = {s: {"model": ErrorBody, "description": d} for s, d in (
    (408, "the body came too slowly"), (413, "the body is larger than the limit"),
    (415, "the body is not JSON"), (429, "the client's or the server's clip requests are at their limit"),
    (503, "the server is shutting down; send it to another instance"))}


# ---------------------------------------------------------------- the app

def create_app(rt: Runtime) -> FastAPI:
    app = FastAPIOffline(title="VINN motion service", version="1.0",
                         description="Locomotion synthesis with variational interpolating neural networks.")
    metrics, cfg = rt.metrics, rt.cfg
    ClipRequest, ClipItem, ClipBatch = clip_models(cfg, rt.models)
    body_schema = {"oneOf": [{"$ref": "#/components/schemas/ClipRequest"}, {"$ref": "#/components/schemas/ClipBatch"}]}

    @app.exception_handler(Refusal)
    async def _refused(request: Request, e: Refusal):
        return _error(e.status, [_item(e.loc, e.msg, e.kind)], e.headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, e: RequestValidationError):
        return _error(422, [_item(err.get("loc", ()), err.get("msg", ""), err.get("type", "value_error"))
                            for err in e.errors()])

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, e: StarletteHTTPException):
        headers = getattr(e, "headers", None)
        if e.status_code == 405:  # Allow: every method of every route on this path, not the first's
            methods = sorted({m for r in app.routes if getattr(r, "path_regex", None) is not None
                              and r.path_regex.match(request.url.path) for m in (getattr(r, "methods", None) or ())})
            headers = {**(headers or {}), "Allow": ", ".join(methods)}
        return _error(e.status_code, [_item((), str(e.detail), "http_error")], headers)

    @app.exception_handler(Exception)
    async def _failed(request: Request, e: Exception):  # a bug: said in the one shape, logged in full
        access.error("request failed", exc_info=e, extra={"fields": {"path": request.url.path}})
        return _error(500, [_item((), f"internal error ({type(e).__name__}); the server logged it", "server_error")])

    def client_of(request: Request) -> Client:
        return request.scope.get("state", {}).get("client", ANONYMOUS)

    @app.post("/clips", summary="Generate clips as BVH (a zip for several)",
              openapi_extra={"requestBody": {"required": True, "content": {"application/json": {"schema": body_schema}}}},
              response_class=FileResponse,
              responses={200: {"content": {m: {"schema": {"type": "string", "format": "binary"}}
                                           for m in [FORMATS[f][1] for f in available_formats()] + ["application/zip"]},
                               "description": "one clip as BVH (or GLB, USD), several as a zip of them"},
                         **ERRORS, **CLIP_ERRORS, 404: {"model": ErrorBody, "description": "no such skeleton"}})
    async def clips(request: Request):
        """One clip spec, or {"clips": [spec, ...]}; `count` > 1 or a list returns a zip."""
        status = "422"
        try:
            if rt.draining:
                raise Refusal(503, "server is shutting down; send the request to another instance",
                              ("body",), "unavailable", {"Retry-After": "1"})
            _shed(rt)
            body = _parse(await _body(request, cfg.max_message_bytes, cfg.http_body_timeout_s),
                          ClipRequest, ClipBatch)
            model, specs = _plan(rt, body)
            out = _output(rt, body)
            client = client_of(request)
            t0 = time.perf_counter()
            try:
                rt.ledger.clip_request(client)
            except LimitReached as e:
                raise Refusal(429, f"{e}; wait for one to finish", ("body",), "too_many", {"Retry-After": "1"}) from None
            metrics.clips_busy.inc()
            try:
                queue = client.name if client is not ANONYMOUS else f"anonymous@{_peer(request)}"
                path, media = await _unless_gone(request, rt.clips.run(queue, model.name, specs, out))
            except ClipFailed as e:
                raise Refusal(e.status, e.message, ("body",), "unavailable" if e.status == 503 else "server_error",
                              {"Retry-After": "1"} if e.status == 503 else None) from None
            finally:
                rt.ledger.release("clips", client)
                metrics.clips_busy.dec()
            metrics.clip_seconds.observe(time.perf_counter() - t0)
            status = "200"
            request.scope.setdefault("state", {})["clips"] = len(specs)
            name = "clips.zip" if media == "application/zip" else f"clip.{FORMATS[out.format][0]}"
            return FileResponse(path, media_type=media, filename=name,
                                background=BackgroundTask(Path(path).unlink, missing_ok=True))
        except Refusal as e:
            status = str(e.status)
            raise
        except ClientGone:
            status = "499"  # nginx's word for it: nobody reads this answer
            return Response(status_code=499)
        finally:
            metrics.clips.labels(status).inc()

    @app.get("/models", response_model=Models, responses=ERRORS)
    async def models():
        return {"default": rt.default, "models": [model_summary(m, rt.default, rt.engine(m.name).model.name)
                                                      for m in rt.models.values()]}

    @app.get("/skeleton", response_model=Skeleton, responses=ERRORS)
    async def skeleton(model: Literal[tuple(rt.models)] | None = Query(None, description="a served model")):
        return {**skeleton_summary(rt.model(model or "")), "units": "metres"}

    rig_errors = {**ERRORS, 413: {"model": ErrorBody, "description": "the file is larger than max_message_bytes, "
                                                                     "or reading it needs more than rig_memory_mb"},
                  415: {"model": ErrorBody, "description": "a form without a file field"},
                  429: {"model": ErrorBody, "description": "the key holds its quota of rigs (count or bytes), "
                                                           "or rig_queue files wait to be read"},
                  507: {"model": ErrorBody, "description": "the server holds max_skeletons rigs"}}

    @app.post("/skeletons", response_model=SkeletonInfo, status_code=201, summary="Bring your own rig",
              openapi_extra={"requestBody": {"required": True, "description": RIG_BODY.format(
                  limit=cfg.max_message_bytes, joints=MAX_JOINTS, nodes=MAX_NODES), "content": {
                  **{m: {"schema": {"type": "string", "format": "binary"}}
                     for m in ("application/octet-stream", "model/gltf-binary", "model/gltf+json", "text/plain")},
                  "multipart/form-data": {"schema": {"type": "object", "required": ["file"], "properties": {
                      "file": {"type": "string", "format": "binary"}}}}}}},
              responses={**rig_errors, 422: {"model": ErrorBody, "description": "not a rig, or one that cannot be "
                                                                                  "mapped (the message names the missing joints)"}})
    async def add_skeleton(request: Request,
                           name: str = Query("rig", max_length=64, description="what to call it"),
                           # 4,000 characters of any kind encode to at most 48 KB of URL: clients
                           # refuse queries past 64 KB (httpx, urllib3), which 20,000 had allowed
                           mapping: str | None = Query(None, max_length=MAX_MAPPING_CHARS,
                                                       description='JSON {"rig joint": "model joint"} over the pairs '
                                                                   'found by name'),
                           units_per_metre: float | None = Query(
                               None, ge=UNITS_PER_METRE[0], le=UNITS_PER_METRE[1], description=(
                                   "the rig's units (100: centimetres); by default as if its legs were as long "
                                   "as the capture's (which must come to the same bounds)"))):
        """A rig as the raw body (BVH, glTF JSON or GLB) or a form's `file` field: its joints,
        and the mapping onto the model's joints that its clips will use."""
        client = client_of(request)
        _shed(rt)
        data = await _rig_upload(request, cfg.max_message_bytes, cfg.http_body_timeout_s)
        explicit = _mapping(mapping)
        try:
            nbytes = sum(map(len, data))
            rt.skeletons.room(client, nbytes)  # before the file is read: a full key costs nothing
            rig = await rt.rigs.read(data, name)
            e = await asyncio.to_thread(rt.skeletons.add, rig, nbytes, client, explicit, units_per_metre)
        except RigReadError as err:
            raise Refusal(err.status, err.message, ("body",), err.kind,
                          {"Retry-After": "1"} if err.status == 429 else None) from None
        except RetargetError as err:
            raise Refusal(422, str(err), ("body",), "bad_rig") from None
        except QuotaReached as err:
            raise Refusal(429, str(err), ("body",), "quota") from None
        except LookupError as err:
            raise Refusal(507, str(err), ("body",), "full") from None
        return e.summary()

    @app.get("/skeletons/{skeleton_id}", response_model=SkeletonInfo,
             responses={**ERRORS, 404: {"model": ErrorBody, "description": "no such rig"}})
    async def get_skeleton(skeleton_id: str):
        try:
            return rt.skeletons.get(skeleton_id).summary()
        except KeyError as e:
            raise Refusal(404, str(e.args[0]), ("path", "skeleton_id"), "not_found") from None

    @app.delete("/skeletons/{skeleton_id}", status_code=204, response_class=Response,
                responses={**ERRORS, 403: {"model": ErrorBody, "description": "another client's rig"},
                           404: {"model": ErrorBody, "description": "no such rig"}})
    async def delete_skeleton(skeleton_id: str, request: Request):
        try:
            rt.skeletons.delete(skeleton_id, client_of(request).name)
        except KeyError as e:
            raise Refusal(404, str(e.args[0]), ("path", "skeleton_id"), "not_found") from None
        except PermissionError as e:
            raise Refusal(403, str(e), ("path", "skeleton_id"), "forbidden") from None
        return Response(status_code=204)

    @app.get("/healthz", response_model=Health, responses={})
    async def healthz():
        return {"status": "alive"}

    @app.get("/readyz", response_model=Health,
             responses={503: {"model": Health, "description": "starting or draining"}})
    async def readyz():
        if rt.ready and not rt.draining:
            return {"status": "ready", "models": list(rt.models)}
        return JSONResponse({"status": "draining" if rt.draining else "starting"}, status_code=503,
                            headers={"Retry-After": "1"})

    @app.get("/metrics", response_class=PlainTextResponse, responses={
        200: {"content": {"text/plain": {"schema": {"type": "string"}}}, "description": "Prometheus text format"},
        401: ERRORS[401]})
    async def prometheus():
        return PlainTextResponse(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    def openapi():
        """FastAPI's document plus the clip request's schemas (the body /clips parses itself)
        and, with keys on, the bearer scheme (the probes need none)."""
        if app.openapi_schema:
            return app.openapi_schema
        from fastapi.openapi.utils import get_openapi
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        for m in (ClipRequest, ClipBatch):
            s = m.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(s.pop("$defs", {}))
            schemas[m.__name__] = s
        schemas.pop("HTTPValidationError", None)
        schemas.pop("ValidationError", None)
        for path, ops in doc["paths"].items():
            for op in ops.values():
                for code, r in op.get("responses", {}).items():
                    if code[0] in "45" and path != "/readyz":  # every refusal in the one shape, as JSON
                        r["content"] = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
                if rt.keys.required and path in PROBES:
                    op["security"] = []
                elif not rt.keys.required:
                    op["responses"].pop("401", None)
        if rt.keys.required:
            doc["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
            doc["security"] = [{"bearer": []}]
        app.openapi_schema = doc
        return doc

    app.openapi = openapi
    return app


def _shed(rt: Runtime) -> None:
    """503 for new work while the process's memory is above its mark (Runtime.over_memory)."""
    if (why := rt.over_memory()) is not None:
        raise Refusal(503, why, ("body",), "unavailable", {"Retry-After": "5"})


class ClientGone(Exception):
    """The client disconnected before its answer was ready."""


async def _unless_gone(request: Request, work):
    """work's result, unless the client disconnects first: then the work is cancelled (a
    clip job stops in its worker) and ClientGone raised. The body has been read whole, so
    the next message the server has for this request is its disconnect."""
    job = asyncio.ensure_future(work)
    gone = asyncio.ensure_future(request.receive())
    try:
        while True:
            done, _ = await asyncio.wait({job, gone}, return_when=asyncio.FIRST_COMPLETED)
            if job in done:
                return job.result()
            if gone.result()["type"] == "http.disconnect":
                job.cancel()
                raise ClientGone()
            gone = asyncio.ensure_future(request.receive())
    finally:
        gone.cancel()
        if not job.done():
            job.cancel()


def _peer(request: Request) -> str:
    return request.client.host if request.client else "unknown"


class Gate:
    """ASGI middleware in front of everything: the API key (the probes are open), and one
    JSON log line per request naming its client."""

    def __init__(self, app, rt: Runtime):
        self.app, self.rt = app, rt

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0, seen = time.perf_counter(), {"status": 0, "bytes": 0}
        raw = scope.get("headers") or []
        names = [k for k, _ in raw]
        open_path = scope["path"] in PROBES
        auth = [v for k, v in raw if k == b"authorization"]
        client = ANONYMOUS if open_path else None if len(auth) > 1 else \
            self.rt.keys.client((auth or [b""])[0].decode("latin-1"))
        scope.setdefault("state", {})["client"] = client

        async def sending(message):
            if message["type"] == "http.response.start":
                seen["status"] = message["status"]
            elif message["type"] == "http.response.body":
                seen["bytes"] += len(message.get("body", b""))
            await send(message)
        try:
            if b"transfer-encoding" in names and b"content-length" in names:  # request smuggling's shape
                await _error(400, [_item(("header", "transfer-encoding"), "a request may not carry both "
                                         "Transfer-Encoding and Content-Length", "bad_request")],
                             {"Connection": "close"})(scope, receive, sending)
            elif client is None:
                self.rt.metrics.rejected.labels("UNAUTHENTICATED").inc()
                await _error(401, [_item(("header", "authorization"), ONE_KEY if len(auth) > 1 else
                                         "an API key is required: Authorization: Bearer KEY", "unauthenticated")],
                             {"WWW-Authenticate": 'Bearer realm="vinn"'})(scope, receive, sending)
            else:
                await self.app(scope, receive, sending)
        except Exception:
            if seen["status"] != 500:  # answered 500 and logged by the app's handler: not again by uvicorn
                raise
        finally:
            self.rt.metrics.requests.labels(client.name if client else "unauthenticated", "rest",
                                            str(seen["status"])).inc()
            if not (open_path and seen["status"] == 200):  # probes every few seconds: only their failures
                access.info("request", extra={"fields": {
                    "client": client.name if client else "unauthenticated", "peer": (scope.get("client") or ["?"])[0],
                    "method": scope["method"], "path": scope["path"], "status": seen["status"],
                    "duration_ms": round(1000 * (time.perf_counter() - t0), 1), "bytes": seen["bytes"],
                    **({"clips": scope["state"]["clips"]} if "clips" in scope["state"] else {})}})
