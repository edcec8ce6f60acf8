"""The REST API (FastAPI): whole clips as BVH files, models, skeletons, health, metrics, one
router per resource.

Its OpenAPI document is the contract: the clip request's schema carries the limits and
the cross-field rules the server enforces (built from this server's settings and models),
and every refusal has one shape, `{"detail": [{"loc", "msg", "type"}]}`, naming the field.
"""
from fastapi import FastAPI
from fastapi_offline import FastAPIOffline

from ..runtime import Runtime
from . import clips, errors, models, probes, skeletons
from .openapi import document
from .schemas import clip_models


def create_app(rt: Runtime) -> FastAPI:
    app = FastAPIOffline(title="VINN motion service", version="1.0",
                         description="Locomotion synthesis with variational interpolating neural networks.")
    ClipRequest, _, ClipBatch = clip_models(rt.cfg, rt.models)
    errors.install(app)
    for r in (clips.router(rt, ClipRequest, ClipBatch), models.router(rt), skeletons.router(rt), probes.router(rt)):
        app.include_router(r)
    app.openapi = lambda: document(app, rt, ClipRequest, ClipBatch)
    return app
