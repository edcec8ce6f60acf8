"""The skeletons: the model's own (GET /skeleton), and the rigs a client brings (POST, GET and
DELETE /skeletons), read in a child process and stored per key."""
import asyncio
import json
from typing import Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from vinn.motion.gltf import MAX_JOINTS, MAX_NODES
from vinn.runtime.retarget import UNITS_PER_METRE, RetargetError

from ..messages import skeleton_summary
from ..rig_reader import RigReadError
from ..runtime import Runtime
from ..skeletons import QuotaReached
from .bodies import rig_upload
from .errors import ERRORS, Refusal, refusals
from .gate import client_of, shed
from .schemas import Skeleton, SkeletonInfo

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


def router(rt: Runtime) -> APIRouter:
    router = APIRouter()
    cfg = rt.cfg

    @router.get("/skeleton", response_model=Skeleton, responses=ERRORS)
    async def skeleton(model: Literal[tuple(rt.models)] | None = Query(None, description="a served model")):
        return {**skeleton_summary(rt.model(model or "")), "units": "metres"}

    rig_errors = {**ERRORS, **refusals({
        413: "the file is larger than max_message_bytes, or reading it needs more than rig_memory_mb",
        415: "a form without a file field",
        429: "the key holds its quota of rigs (count or bytes), or rig_queue files wait to be read",
        507: "the server holds max_skeletons rigs"})}

    @router.post(
        "/skeletons",
        response_model=SkeletonInfo,
        status_code=201,
        summary="Bring your own rig",
        openapi_extra={
            "requestBody": {
                "required": True,
                "description": RIG_BODY.format(limit=cfg.max_message_bytes, joints=MAX_JOINTS, nodes=MAX_NODES),
                "content": {
                    **{
                        m: {"schema": {"type": "string", "format": "binary"}}
                        for m in ("application/octet-stream", "model/gltf-binary", "model/gltf+json", "text/plain")
                    },
                    "multipart/form-data": {
                        "schema": {
                            "type": "object",
                            "required": ["file"],
                            "properties": {"file": {"type": "string", "format": "binary"}},
                        }
                    },
                },
            }
        },
        responses={**rig_errors, **refusals({
            422: "not a rig, or one that cannot be mapped (the message names the missing joints)"})},
    )
    async def add_skeleton(
        request: Request,
        name: str = Query("rig", max_length=64, description="what to call it"),
        # 4,000 characters of any kind encode to at most 48 KB of URL: clients
        # refuse queries past 64 KB (httpx, urllib3), which 20,000 had allowed
        mapping: str | None = Query(
            None,
            max_length=MAX_MAPPING_CHARS,
            description='JSON {"rig joint": "model joint"} over the pairs found by name',
        ),
        units_per_metre: float | None = Query(
            None,
            ge=UNITS_PER_METRE[0],
            le=UNITS_PER_METRE[1],
            description=(
                "the rig's units (100: centimetres); by default as if its legs were as long "
                "as the capture's (which must come to the same bounds)"
            ),
        ),
    ):
        """A rig as the raw body (BVH, glTF JSON or GLB) or a form's `file` field: its joints,
        and the mapping onto the model's joints that its clips will use."""
        client = client_of(request)
        shed(rt)
        data = await rig_upload(request, cfg.max_message_bytes, cfg.http_body_timeout_s)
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

    @router.get("/skeletons/{skeleton_id}", response_model=SkeletonInfo,
                responses={**ERRORS, **refusals({404: "no such rig"})})
    async def get_skeleton(skeleton_id: str):
        try:
            return rt.skeletons.get(skeleton_id).summary()
        except KeyError as e:
            raise Refusal(404, str(e.args[0]), ("path", "skeleton_id"), "not_found") from None

    @router.delete("/skeletons/{skeleton_id}", status_code=204, response_class=Response,
                   responses={**ERRORS, **refusals({403: "another client's rig", 404: "no such rig"})})
    async def delete_skeleton(skeleton_id: str, request: Request):
        try:
            rt.skeletons.delete(skeleton_id, client_of(request).name)
        except KeyError as e:
            raise Refusal(404, str(e.args[0]), ("path", "skeleton_id"), "not_found") from None
        except PermissionError as e:
            raise Refusal(403, str(e), ("path", "skeleton_id"), "forbidden") from None
        return Response(status_code=204)

    return router
