"""GET /models: the served models, their styles, gaits, speeds and levels of detail."""
from fastapi import APIRouter

from ..messages import model_summary
from ..runtime import Runtime
from .errors import ERRORS
from .schemas import Models


def router(rt: Runtime) -> APIRouter:
    router = APIRouter()

    @router.get("/models", response_model=Models, responses=ERRORS)
    async def models():
        return {"default": rt.default, "models": [model_summary(m, rt.default, rt.engine(m.name).model.name)
                                                      for m in rt.models.values()]}

    return router
