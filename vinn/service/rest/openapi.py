"""The OpenAPI document, which is the contract: FastAPI's own, plus the clip request's schemas
(the body /clips parses itself, with its limits and cross-field rules), every refusal in the
one error shape and, with keys on, the bearer scheme."""
from fastapi import FastAPI
from pydantic import BaseModel

from ..auth import PROBES
from ..runtime import Runtime


def document(app: FastAPI, rt: Runtime, ClipRequest: type[BaseModel], ClipBatch: type[BaseModel]) -> dict:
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
