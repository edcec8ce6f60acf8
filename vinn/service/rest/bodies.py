"""Request bodies read within the server's limits: size (413), time (408) and kind (415),
kept in pieces, and a rig upload as the raw body or a form's `file` field."""
import asyncio

from fastapi import Request

from .errors import Refusal


async def chunks(request: Request, limit: int, timeout: float, json_only: bool = True) -> list[bytes]:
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


async def body(request: Request, limit: int, timeout: float) -> bytes:
    """The request's JSON body (see chunks), in one piece for the parser."""
    return b"".join(await chunks(request, limit, timeout))


async def rig_upload(request: Request, limit: int, timeout: float) -> list[bytes]:
    """A rig file, in pieces: the raw body, or a multipart form's `file` field (curl -F file=@rig.bvh)."""
    raw = await chunks(request, limit, timeout, json_only=False)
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
