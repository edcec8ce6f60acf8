"""The request and response models of the REST API, built from this server's settings and
models: what the schema allows is what the server takes."""
from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from vinn.config import GESTURES, MAX_GESTURE_SECONDS, Sampling
from vinn.nets.checkpoint import TrainedModel
from vinn.runtime.export import available_formats
from vinn.runtime.synthesis import CLIP

_integral = BeforeValidator(lambda v: int(v) if isinstance(v, float) and v.is_integer() else v)


def whole(lo: int, hi: int):
    """JSON Schema's integer in [lo, hi]: 3 and 3.0 alike (requests are parsed strictly:
    no "3", no true)."""
    return Annotated[int, Field(ge=lo, le=hi), _integral]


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
