from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Clock(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CLOCK_UNSPECIFIED: _ClassVar[Clock]
    CLOCK_REAL_TIME: _ClassVar[Clock]
    CLOCK_LOCKSTEP: _ClassVar[Clock]

class Sampling(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SAMPLING_UNSPECIFIED: _ClassVar[Sampling]
    SAMPLING_FRAME: _ClassVar[Sampling]
    SAMPLING_STEP: _ClassVar[Sampling]
    SAMPLING_SMOOTH: _ClassVar[Sampling]
CLOCK_UNSPECIFIED: Clock
CLOCK_REAL_TIME: Clock
CLOCK_LOCKSTEP: Clock
SAMPLING_UNSPECIFIED: Sampling
SAMPLING_FRAME: Sampling
SAMPLING_STEP: Sampling
SAMPLING_SMOOTH: Sampling

class Vec2(_message.Message):
    __slots__ = ("x", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    z: float
    def __init__(self, x: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Vec3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Start(_message.Message):
    __slots__ = ("model", "seed", "style", "position", "heading", "clock", "sampling", "skeleton")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    STYLE_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    CLOCK_FIELD_NUMBER: _ClassVar[int]
    SAMPLING_FIELD_NUMBER: _ClassVar[int]
    SKELETON_FIELD_NUMBER: _ClassVar[int]
    model: str
    seed: int
    style: str
    position: Vec2
    heading: float
    clock: Clock
    sampling: Sampling
    skeleton: str
    def __init__(self, model: _Optional[str] = ..., seed: _Optional[int] = ..., style: _Optional[str] = ..., position: _Optional[_Union[Vec2, _Mapping]] = ..., heading: _Optional[float] = ..., clock: _Optional[_Union[Clock, str]] = ..., sampling: _Optional[_Union[Sampling, str]] = ..., skeleton: _Optional[str] = ...) -> None: ...

class Control(_message.Message):
    __slots__ = ("velocity", "facing", "gait", "speed", "style", "trajectory", "gesture", "gesture_seconds", "model", "goal", "goal_facing", "position")
    VELOCITY_FIELD_NUMBER: _ClassVar[int]
    FACING_FIELD_NUMBER: _ClassVar[int]
    GAIT_FIELD_NUMBER: _ClassVar[int]
    SPEED_FIELD_NUMBER: _ClassVar[int]
    STYLE_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    GESTURE_FIELD_NUMBER: _ClassVar[int]
    GESTURE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    GOAL_FACING_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    velocity: Vec2
    facing: float
    gait: str
    speed: float
    style: str
    trajectory: _containers.RepeatedCompositeFieldContainer[Vec2]
    gesture: str
    gesture_seconds: float
    model: str
    goal: Vec2
    goal_facing: float
    position: Vec2
    def __init__(self, velocity: _Optional[_Union[Vec2, _Mapping]] = ..., facing: _Optional[float] = ..., gait: _Optional[str] = ..., speed: _Optional[float] = ..., style: _Optional[str] = ..., trajectory: _Optional[_Iterable[_Union[Vec2, _Mapping]]] = ..., gesture: _Optional[str] = ..., gesture_seconds: _Optional[float] = ..., model: _Optional[str] = ..., goal: _Optional[_Union[Vec2, _Mapping]] = ..., goal_facing: _Optional[float] = ..., position: _Optional[_Union[Vec2, _Mapping]] = ...) -> None: ...

class Advance(_message.Message):
    __slots__ = ("frames",)
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    frames: int
    def __init__(self, frames: _Optional[int] = ...) -> None: ...

class AvatarRequest(_message.Message):
    __slots__ = ("start", "control", "advance")
    START_FIELD_NUMBER: _ClassVar[int]
    CONTROL_FIELD_NUMBER: _ClassVar[int]
    ADVANCE_FIELD_NUMBER: _ClassVar[int]
    start: Start
    control: Control
    advance: Advance
    def __init__(self, start: _Optional[_Union[Start, _Mapping]] = ..., control: _Optional[_Union[Control, _Mapping]] = ..., advance: _Optional[_Union[Advance, _Mapping]] = ...) -> None: ...

class Skeleton(_message.Message):
    __slots__ = ("joint_names", "parents", "offsets", "fps", "foot_contacts", "model", "id")
    JOINT_NAMES_FIELD_NUMBER: _ClassVar[int]
    PARENTS_FIELD_NUMBER: _ClassVar[int]
    OFFSETS_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    FOOT_CONTACTS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    ID_FIELD_NUMBER: _ClassVar[int]
    joint_names: _containers.RepeatedScalarFieldContainer[str]
    parents: _containers.RepeatedScalarFieldContainer[int]
    offsets: _containers.RepeatedScalarFieldContainer[float]
    fps: float
    foot_contacts: _containers.RepeatedScalarFieldContainer[str]
    model: str
    id: str
    def __init__(self, joint_names: _Optional[_Iterable[str]] = ..., parents: _Optional[_Iterable[int]] = ..., offsets: _Optional[_Iterable[float]] = ..., fps: _Optional[float] = ..., foot_contacts: _Optional[_Iterable[str]] = ..., model: _Optional[str] = ..., id: _Optional[str] = ...) -> None: ...

class Header(_message.Message):
    __slots__ = ("session_id", "skeleton", "clock", "skeleton_index")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    SKELETON_FIELD_NUMBER: _ClassVar[int]
    CLOCK_FIELD_NUMBER: _ClassVar[int]
    SKELETON_INDEX_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    skeleton: Skeleton
    clock: Clock
    skeleton_index: int
    def __init__(self, session_id: _Optional[str] = ..., skeleton: _Optional[_Union[Skeleton, _Mapping]] = ..., clock: _Optional[_Union[Clock, str]] = ..., skeleton_index: _Optional[int] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("index", "root_position", "heading", "rotations", "positions", "contacts", "phase")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    ROOT_POSITION_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    ROTATIONS_FIELD_NUMBER: _ClassVar[int]
    POSITIONS_FIELD_NUMBER: _ClassVar[int]
    CONTACTS_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    index: int
    root_position: Vec3
    heading: float
    rotations: _containers.RepeatedScalarFieldContainer[float]
    positions: _containers.RepeatedScalarFieldContainer[float]
    contacts: _containers.RepeatedScalarFieldContainer[float]
    phase: float
    def __init__(self, index: _Optional[int] = ..., root_position: _Optional[_Union[Vec3, _Mapping]] = ..., heading: _Optional[float] = ..., rotations: _Optional[_Iterable[float]] = ..., positions: _Optional[_Iterable[float]] = ..., contacts: _Optional[_Iterable[float]] = ..., phase: _Optional[float] = ...) -> None: ...

class AvatarResponse(_message.Message):
    __slots__ = ("header", "frame", "dropped_frames")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FRAMES_FIELD_NUMBER: _ClassVar[int]
    header: Header
    frame: Frame
    dropped_frames: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., frame: _Optional[_Union[Frame, _Mapping]] = ..., dropped_frames: _Optional[int] = ...) -> None: ...

class CrowdAdd(_message.Message):
    __slots__ = ("id", "seed", "style", "position", "heading", "sampling", "model", "skeleton")
    ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    STYLE_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    SAMPLING_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    SKELETON_FIELD_NUMBER: _ClassVar[int]
    id: int
    seed: int
    style: str
    position: Vec2
    heading: float
    sampling: Sampling
    model: str
    skeleton: str
    def __init__(self, id: _Optional[int] = ..., seed: _Optional[int] = ..., style: _Optional[str] = ..., position: _Optional[_Union[Vec2, _Mapping]] = ..., heading: _Optional[float] = ..., sampling: _Optional[_Union[Sampling, str]] = ..., model: _Optional[str] = ..., skeleton: _Optional[str] = ...) -> None: ...

class CrowdControl(_message.Message):
    __slots__ = ("id", "control")
    ID_FIELD_NUMBER: _ClassVar[int]
    CONTROL_FIELD_NUMBER: _ClassVar[int]
    id: int
    control: Control
    def __init__(self, id: _Optional[int] = ..., control: _Optional[_Union[Control, _Mapping]] = ...) -> None: ...

class CrowdRequest(_message.Message):
    __slots__ = ("model", "add", "remove", "control", "frames", "velocity_ids", "velocities", "skeleton")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    ADD_FIELD_NUMBER: _ClassVar[int]
    REMOVE_FIELD_NUMBER: _ClassVar[int]
    CONTROL_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_IDS_FIELD_NUMBER: _ClassVar[int]
    VELOCITIES_FIELD_NUMBER: _ClassVar[int]
    SKELETON_FIELD_NUMBER: _ClassVar[int]
    model: str
    add: _containers.RepeatedCompositeFieldContainer[CrowdAdd]
    remove: _containers.RepeatedScalarFieldContainer[int]
    control: _containers.RepeatedCompositeFieldContainer[CrowdControl]
    frames: int
    velocity_ids: _containers.RepeatedScalarFieldContainer[int]
    velocities: bytes
    skeleton: str
    def __init__(self, model: _Optional[str] = ..., add: _Optional[_Iterable[_Union[CrowdAdd, _Mapping]]] = ..., remove: _Optional[_Iterable[int]] = ..., control: _Optional[_Iterable[_Union[CrowdControl, _Mapping]]] = ..., frames: _Optional[int] = ..., velocity_ids: _Optional[_Iterable[int]] = ..., velocities: _Optional[bytes] = ..., skeleton: _Optional[str] = ...) -> None: ...

class CrowdFrames(_message.Message):
    __slots__ = ("ids", "frame_index", "root_positions", "headings", "rotations", "positions", "contacts", "phases", "skeletons")
    IDS_FIELD_NUMBER: _ClassVar[int]
    FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    ROOT_POSITIONS_FIELD_NUMBER: _ClassVar[int]
    HEADINGS_FIELD_NUMBER: _ClassVar[int]
    ROTATIONS_FIELD_NUMBER: _ClassVar[int]
    POSITIONS_FIELD_NUMBER: _ClassVar[int]
    CONTACTS_FIELD_NUMBER: _ClassVar[int]
    PHASES_FIELD_NUMBER: _ClassVar[int]
    SKELETONS_FIELD_NUMBER: _ClassVar[int]
    ids: _containers.RepeatedScalarFieldContainer[int]
    frame_index: bytes
    root_positions: bytes
    headings: bytes
    rotations: bytes
    positions: bytes
    contacts: bytes
    phases: bytes
    skeletons: bytes
    def __init__(self, ids: _Optional[_Iterable[int]] = ..., frame_index: _Optional[bytes] = ..., root_positions: _Optional[bytes] = ..., headings: _Optional[bytes] = ..., rotations: _Optional[bytes] = ..., positions: _Optional[bytes] = ..., contacts: _Optional[bytes] = ..., phases: _Optional[bytes] = ..., skeletons: _Optional[bytes] = ...) -> None: ...

class CrowdResponse(_message.Message):
    __slots__ = ("header", "frames")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    header: Header
    frames: CrowdFrames
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., frames: _Optional[_Union[CrowdFrames, _Mapping]] = ...) -> None: ...

class GetSkeletonRequest(_message.Message):
    __slots__ = ("model",)
    MODEL_FIELD_NUMBER: _ClassVar[int]
    model: str
    def __init__(self, model: _Optional[str] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "kind", "variational_layers", "styles", "gaits", "fps", "licence", "is_default", "max_speed", "gestures", "natural_walk", "natural_run", "lod_group", "mflop_per_frame")
    class NaturalWalkEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    class NaturalRunEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    VARIATIONAL_LAYERS_FIELD_NUMBER: _ClassVar[int]
    STYLES_FIELD_NUMBER: _ClassVar[int]
    GAITS_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    LICENCE_FIELD_NUMBER: _ClassVar[int]
    IS_DEFAULT_FIELD_NUMBER: _ClassVar[int]
    MAX_SPEED_FIELD_NUMBER: _ClassVar[int]
    GESTURES_FIELD_NUMBER: _ClassVar[int]
    NATURAL_WALK_FIELD_NUMBER: _ClassVar[int]
    NATURAL_RUN_FIELD_NUMBER: _ClassVar[int]
    LOD_GROUP_FIELD_NUMBER: _ClassVar[int]
    MFLOP_PER_FRAME_FIELD_NUMBER: _ClassVar[int]
    name: str
    kind: str
    variational_layers: _containers.RepeatedScalarFieldContainer[int]
    styles: _containers.RepeatedScalarFieldContainer[str]
    gaits: _containers.RepeatedScalarFieldContainer[str]
    fps: float
    licence: str
    is_default: bool
    max_speed: float
    gestures: _containers.RepeatedScalarFieldContainer[str]
    natural_walk: _containers.ScalarMap[str, float]
    natural_run: _containers.ScalarMap[str, float]
    lod_group: str
    mflop_per_frame: float
    def __init__(self, name: _Optional[str] = ..., kind: _Optional[str] = ..., variational_layers: _Optional[_Iterable[int]] = ..., styles: _Optional[_Iterable[str]] = ..., gaits: _Optional[_Iterable[str]] = ..., fps: _Optional[float] = ..., licence: _Optional[str] = ..., is_default: _Optional[bool] = ..., max_speed: _Optional[float] = ..., gestures: _Optional[_Iterable[str]] = ..., natural_walk: _Optional[_Mapping[str, float]] = ..., natural_run: _Optional[_Mapping[str, float]] = ..., lod_group: _Optional[str] = ..., mflop_per_frame: _Optional[float] = ...) -> None: ...

class ListModelsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListModelsResponse(_message.Message):
    __slots__ = ("models",)
    MODELS_FIELD_NUMBER: _ClassVar[int]
    models: _containers.RepeatedCompositeFieldContainer[ModelInfo]
    def __init__(self, models: _Optional[_Iterable[_Union[ModelInfo, _Mapping]]] = ...) -> None: ...
