"""The gRPC service (protos/vinn/v1/vinn.proto): its two streams over their shared core
(avatar.py, crowd.py, core.py), and the unary calls for the skeleton and the models."""
from __future__ import annotations

import grpc

from ...gen.vinn.v1 import vinn_pb2 as pb
from ...gen.vinn.v1 import vinn_pb2_grpc as pb_grpc
from ..messages import BadMessage, model_info, parse, skeleton_message
from .avatar import AvatarStreams
from .core import bounded
from .crowd import CrowdStreams


class MotionService(AvatarStreams, CrowdStreams, pb_grpc.MotionServicer):
    async def GetSkeleton(self, request, context):
        try:
            return skeleton_message(self.rt.model(parse(pb.GetSkeletonRequest, request).model))
        except BadMessage as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, bounded(str(e)))
        except KeyError as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, bounded(str(e.args[0])))

    async def ListModels(self, request, context):
        try:
            parse(pb.ListModelsRequest, request)
        except BadMessage as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, bounded(str(e)))
        return pb.ListModelsResponse(models=[model_info(m, self.rt.default, self.rt.engine(m.name).model.name)
                                             for m in self.rt.models.values()])
