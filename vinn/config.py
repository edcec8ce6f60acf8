"""Typed configuration: features, network and training in one place.

Defaults are the paper's setup; `vinn/configs/*.toml` files override them.
"""
from __future__ import annotations

import enum
import tomllib
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

DEFAULT_MODEL = "vinn-var1n2n3"  # the shipped model that serves, clips and benchmarks by default
# the run-time layouts of eq. 9: name -> (PhaseTable mode, bins); docs/performance.md, "How the engine gets its speed"
PHASE_FUNCTIONS = {"exact": ("exact", 0), "nearest50": ("nearest", 50), "linear10": ("linear", 10)}
DTYPE_NAMES = ("auto", "bf16", "fp32")


class Sampling(enum.StrEnum):
    """When an avatar draws its noise eps (section 3.4): every frame, at each step (foot
    contact), or at each step with a great-circle blend from one sample to the next. The
    controller stores `code` per avatar."""

    FRAME = "frame"
    STEP = "step"
    SMOOTH = "smooth"

    @property
    def code(self) -> int:
        return _SAMPLING_CODES[self]


_SAMPLING_CODES = {s: i for i, s in enumerate(Sampling)}


# what a client asks for -> the condition channels it turns on (FeatureConfig.gestures)
GESTURES = {"none": (), "raise-left": ("raise-left",), "raise-right": ("raise-right",),
            "raise-both": ("raise-left", "raise-right"), "wave-left": ("wave-left",),
            "wave-right": ("wave-right",), "wave-both": ("wave-left", "wave-right"),
            "bow": ("bow",), "guide-left": ("guide-left",), "guide-right": ("guide-right",)}
MAX_GESTURE_SECONDS = 60.0
GESTURE_CONTENTS = {
    "raise-up-left-hand": ("raise-left",), "raise-up-right-hand": ("raise-right",),
    "raise-up-both-hands": ("raise-left", "raise-right"), "wave-left-hand": ("wave-left",),
    "wave-right-hand": ("wave-right",), "wave-both-hands": ("wave-left", "wave-right"),
    # dataset-1's greetings: "-any" is the hand that rises (features.resolve_hands); a
    # goodbye is a wave
    "bow": ("bow",), "guide": ("guide-any",), "bye": ("wave-any",), "byebye": ("wave-left", "wave-right")}


@dataclass
class FeatureConfig:
    """How BVH capture becomes training pairs (docs/model.md, "Features")."""

    fps: float = 60.0
    root_joint: str = "Hips"  # joints above it must be static; it carries the translation
    across_joints: tuple[str, ...] = ("Shoulder_L", "Shoulder_R", "UpperLeg_L", "UpperLeg_R")
    foot_joints: tuple[str, ...] = ("Foot_L", "Toes_L", "Foot_R", "Toes_R")  # heel/toe, L then R
    left_suffix: str = "_L"
    right_suffix: str = "_R"
    facing_sigma_frames: float = 20.0  # Gaussian smoothing of the facing direction (PFNN)
    window: tuple[int, ...] = tuple(range(-60, 60, 10))  # trajectory sample offsets
    future: tuple[int, ...] = (10, 20, 30, 40, 50, 60)  # predicted trajectory offsets
    padding_velocity_frames: int = 10  # clip edges: the path goes on at this mean velocity
    contact_height: float = 5.0  # above the joint's lowest height in the clip, skeleton units
    contact_speed: float = 40.0  # skeleton units per second
    contact_min_frames: int = 3  # shorter contacts or gaps are treated as noise
    standing_phase_rate: float = 3.14159  # rad/s while no steps are taken
    max_step_seconds: float = 1.2  # a longer gap between touch-downs counts as standing
    gaits: tuple[str, ...] = ("stand", "walk", "run")
    content_gait: dict[str, str] = field(default_factory=lambda: {
        "run": "run", "walk": "walk", "walk-turn-left": "walk", "walk-turn-right": "walk",
        "walk-back": "walk", "walk-left": "walk", "walk-right": "walk", "dash": "run",
        **{c: "stand" for c in GESTURE_CONTENTS}})
    # contents read but left out of training: calls and answers without a gesture of their
    # own (three clips) would teach a standing avatar arm moves no condition asks for
    skip_contents: tuple[str, ...] = ("call", "respond")
    # the contents whose speeds are a style's natural walk and run (not backwards, sideways
    # or sprinting: a client that asks for a "run" gets the style's run)
    natural_contents: tuple[str, ...] = ("walk", "walk-turn-left", "walk-turn-right", "run")
    # hand gestures, a condition of x: each channel is one hand's raise or wave; a content
    # names the channels its clips perform (mirroring swaps -left and -right)
    gestures: tuple[str, ...] = ("raise-left", "raise-right", "wave-left", "wave-right", "bow",
                                 "guide-left", "guide-right")
    content_gestures: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(GESTURE_CONTENTS))
    hand_joints: tuple[str, ...] = ("Hand_L", "Hand_R")  # the channels' hands, left then right
    # a channel without a hand is read off another joint moving: (joint, +1 up or -1 down,
    # the threshold in skeleton units): a bow is the head going down
    gesture_joint: dict[str, tuple[str, float, float]] = field(default_factory=lambda: {"bow": ("Head", -1.0, 6.0)})
    hand_rest: float = 5.0  # skeleton units below the hips: a hand at rest is no higher
    gesture_rise: float = 10.0  # skeleton units above rest: the hand is gesturing
    gesture_hold: float = 0.8  # the gesture ends where the hand last is this share of its peak
    gesture_lead_frames: int = 9  # the condition comes on this long before the hand moves
    # a latent per take (each clip and its mirrored copy): learned in training, drawn per
    # avatar at run time, it carries what sets one take apart from another of its style
    take_code: int = 8
    stand_speed: float = 0.15  # m/s: below it the gait is all stand
    move_speed: float = 0.5  # m/s: above it the gait is all the clip's moving gait
    run_speed: float = 2.0  # m/s: walk/run boundary for clips whose name gives no content
    # a run's gait goes in as a blend by its speed: jog_run_share of run (the rest walk) at
    # jog_speeds[0] m/s and below, all run from jog_speeds[1]; with one label for every run the
    # network ran at its runs' mean speed whatever the path asked, and no jog came out
    jog_speeds: tuple[float, float] = (1.6, 2.6)
    jog_run_share: float = 0.5
    gait_smooth_frames: float = 6.0
    units_per_metre: float = 100.0
    name_pattern: str = r"^[^_]+_(?P<content>[^_]+)_(?P<style>[^_]+)_\d+$"
    styles: tuple[str, ...] = ("normal", "active", "elderly", "exhausted", "feminine",
                               "masculine", "youthful", "angry", "chimpira", "giant", "happy",
                               "musical", "not-confident", "proud", "sad")
    # another dataset's names for the same styles (dataset-1's): one vocabulary, more takes
    # per style, a client asks for "elderly" and gets both datasets' old people
    style_aliases: dict[str, str] = field(default_factory=lambda: {
        "old": "elderly", "tired": "exhausted", "childish": "youthful", "masculinity": "masculine"})
    mirror: bool = True

    @property
    def default_style(self) -> str:
        """The style of an avatar that asks for none: the first."""
        return self.styles[0]


@dataclass
class NetworkConfig:
    """PFNN / VINN (eq. 1-4, 9). `variational` names the variational layers, 1-based.
    kind "distilled" is a crowd network learnt from a VINN's outputs (vinn/nets/distilled.py):
    plain layers, the phase as harmonics and eps through a low-rank map as inputs."""

    kind: str = "vinn"  # vinn | pfnn | noise | distilled
    variational: tuple[int, ...] = (1, 2, 3)
    hidden: int = 512
    control_points: int = 4
    dropout_keep: float = 0.7
    noise_std: float = 0.0  # noise baselines: N(0, s^2) added where VINN samples
    sigma_floor: float = 0.0
    harmonics: int = 4  # distilled: cos(k p), sin(k p) for k = 1..harmonics join the input
    eps_rank: int = 32  # distilled: eps (its teacher's width) enters through a map to this many
    eps_width: int = 512  # distilled: the teacher's eps width, so an avatar draws the same eps


@dataclass
class TrainConfig:
    """The paper's section 4.2 as defaults."""

    epochs: int = 50
    batch_size: int = 32
    lr: float = 1e-4
    restart_epochs: tuple[int, ...] = (10, 30)  # cosine warm restarts: T_0 = 10, T_mult = 2
    weight_decay: float = 0.0
    validation_fraction: float = 0.1  # of clips, not frames
    seed: int = 0
    bf16: bool = True
    kl_weight: float = 0.0  # an optional KL term towards N(0, 1) (docs/model.md); 0 = MSE alone
    code_kl_weight: float = 1e-4  # the take codes' KL to N(0, I), per pair
    code_lr_scale: float = 10.0  # a code sees few batches (its take's share of the data)
    threads: int = 0  # 0: torch's default
    # thin contents seen more often: clip-name pattern (re.search) -> times per epoch;
    # dataset-1 has one take per content and style, a few minutes of backwards and side
    # walking in all, beside dataset-2's hours of forward walks
    oversample: dict[str, int] = field(default_factory=dict)
    # clips whose take codes an avatar never draws (re.search on the name): dataset-1's
    # backward and side walks are one take each per person, and their codes learnt the
    # direction with the person; an avatar's direction is its commands'. "": all are drawn
    code_spread_skip: str = ""
    # whether checkpoints carry each style's code spread (train.style_spreads), which the
    # controller then draws an avatar's code from: drawn from all codes', a style only
    # dataset-1 holds gets codes its network never saw it with, and some of its seeds walked
    # backwards when told to walk (docs/history/motion.md); the shipped configs turn it on
    style_code_spreads: bool = False
    # distillation (vinn/training/distill.py): the model whose run-time outputs are learnt,
    # and the share of each epoch's pairs taken from the student's own rollouts (states the
    # capture does not hold, where a student's errors would otherwise compound)
    teacher: str = ""
    rollout_share: float = 0.3
    # distillation: output groups weighted in its MSE (vinn/training/distill.py), others 1
    output_weights: dict[str, float] = field(default_factory=dict)
    # distillation: weight of the gap between the student's joint positions and the forward
    # kinematics of its rotations (normalised by the positions' spread); 0: none. The
    # teacher's two halves disagree by some 3 cm, and a student's errors in each add to that
    fk_weight: float = 0.0


@dataclass
class ControllerConfig:
    """Run-time blending, as in PFNN's demo (its biases), and sampling."""

    bias_pos: float = 3.0  # future positions: weight of the desire 1 - (1 - t)^bias
    bias_dir: float = 1.25  # future directions
    gait_blend: float = 0.1  # per frame, current gait towards the desired one
    pose_blend: float = 0.5  # next input pose: lerp(previous + velocity, prediction)
    max_speed: float = 6.0  # m/s, larger requests are refused
    # steering (step.steer): how fast a commanded velocity is taken up, as a person would
    max_accel: float = 2.5  # m/s^2 of speed, speeding up
    max_decel: float = 1.8  # m/s^2, slowing down: a stop from 3 m/s takes 1.7 s, and the hips,
    # which sway within a stride, slow at under 4 m/s^2 over any 0.2 s (the brake follows it)
    max_turn_rate: float = 360.0  # degrees per second, the velocity's direction
    # a command further than this from the velocity's direction is a reversal: slowed to a
    # stop first, then taken up; nearer, the velocity turns towards it at max_turn_rate
    reversal_deg: float = 120.0
    goal_decel: float = 1.5  # m/s^2: the approach to a goal, v = sqrt(2 a d)
    goal_lead_s: float = 0.08  # the body moves on this long at its speed after its command ends
    goal_min_speed: float = 0.35  # m/s: the last steps' speed (slower, the network stands short)
    goal_radius: float = 0.12  # m: at the goal; it stands (no creep) until the goal is
    goal_release: float = 0.5  # m: this far away again
    goal_face_radius: float = 0.3  # m: from here on it turns to the goal's facing (a person
    # walks to the spot, then turns)
    # the capture's offsets of facing from the direction of travel: diagonals to side_deg
    # walking (run_side_deg faster), backwards from back_deg up to back_speed
    side_deg: float = 45.0
    run_side_deg: float = 20.0
    back_deg: float = 165.0
    walk_speed: float = 1.9  # m/s: above it the avatar runs
    back_speed: float = 1.3  # m/s: the capture's backward walks go to 1.1
    # a pin (set_controls position, a simulator's person followed to the centimetre): the
    # root is pulled towards it by pin_rate of the distance a second, at most pin_speed plus
    # pin_step_share of its own step (a walking body takes up a pull in its stride)
    pin_rate: float = 10.0  # 1/s
    pin_speed: float = 0.2  # m/s
    pin_step_share: float = 0.4
    # m from the origin, farther start positions are refused: positions are float32
    # centimetres, which resolve under a millimetre up to here (1 cm at 100 km)
    max_position: float = 10_000.0
    # the speed loop (step._speed_row): per frame, gain *= exp(rate * relative error)
    speed_loop_rate: float = 0.01
    intensity_rate: float = 0.004  # per frame at 100 % error: the gait's intensity (0 stand, 2 run)
    speed_loop_frames: float = 40.0  # the measured speed's averaging window, about a stride
    settle_frames: int = 45  # the direction loop's facing gives way only after this many frames of a command
    # the speed loop waits this long after a new command: a body slow to start (some take
    # codes) is helped up to speed sooner than the facing's 45 frames would allow
    speed_settle_frames: int = 10
    speed_loop_gain: tuple[float, float] = (0.1, 4.0)
    run_share_rate: float = 0.02  # per frame at 100 % error: a run's share of run (the rest walk)
    lowest_run_share: float = 0.3  # below training's slowest runs (0.5), not to a walk
    # the root's move times a stride (per frame, *= exp(rate * relative error)), the feet held
    # by the locks: where the network's own speeds end (no slower walk in the data) or it
    # follows too slowly, the steps lengthen or shorten within this range
    stride_rate: float = 0.01
    stride_range: tuple[float, float] = (0.6, 1.08)  # longer steps than the legs reach slide
    stride_ease: float = 0.1  # per frame after a new command, the stride back towards 1
    stride_within_deg: float = 20.0  # the stride acts once the travel is this near the asked
    # direction (and eases back to 1 while it is not: a turn or a side step's transient)
    # the brake (step._brake_row), while the command slows: the root's speed is held to at
    # most this share over the command's, so that the body slows with it (the network runs on
    # at its gait's speed, then stands in a few frames); the root's move and the phase slow
    # alike, so the legs cycle as slowly as the body goes; down to stride_range's lowest at a
    # run's speed, lower below it, to brake_floor
    brake_margin: float = 0.05
    brake_slack: float = 0.05  # m/s over that: a standing body's own sway is left alone
    brake_floor: float = 0.2  # at the end of a stop: frozen, the phase made the feet pop
    brake_frames: float = 12.0  # the network's own speed, averaged over about a step: the
    # brake then also evens out the speed's sway within the stride while it slows
    brake_release: float = 0.03  # per frame, once the command no longer slows
    walk_cap: float = 0.04  # at a walk's speeds the brake holds the body's mean to this over the
    # command (a slow walk overshot its command in its first seconds: docs/evaluation.md)
    walk_cap_gain: float = 1.5  # while the speed loop's gain is at most this
    # the direction loop (step._direction_row): per frame, fix += rate * angle off, at most fix_deg
    direction_loop_rate: float = 0.05
    direction_fix_deg: float = 70.0
    direction_loop_frames: float = 20.0  # the travel's averaging window
    direction_give_deg: float = 8.0  # travel still this far off with the path turned its most: the facing gives way
    direction_give_rate: float = 0.02  # per frame, times the angle off: how fast it gives way
    # a gesture that ends pushes its condition to -gesture_release for this many frames
    # (Controller._released): the hand comes down rather than circling
    gesture_release: float = 1.0
    gesture_idle: float = 0.5  # a standing avatar's gestures that are off go in at -this (step.inputs)
    gesture_release_frames: int = 60
    # feet held where the network says they touch, in the rotations sent (pose.frame_pose)
    foot_lock: bool = True
    foot_blend_frames: float = 4.0  # a lock fades in and out over this many frames
    toe_turn_deg: float = 20.0  # the most a toe lock turns its foot (as rig_toe_turn_deg a rig's)
    lock_reach: float = 0.1  # m: a fading contact (0.3 to 0.5) lets go of a joint this far from its lock
    # standing, a foot's contact is at least this (times the stand weight): under 0.5 it starts
    # no lock, over 0.3 it holds one while the foot is near (some take codes mark time on the spot)
    stand_contact: float = 0.45
    stand_reach: float = 2.0  # standing, a lock holds a joint up to (1 + this) lock_reach from it
    # m: standing, a joint its lock holds this near is sent as touching (pose._held_contact)
    contact_shown: float = 0.005
    # a rig's toe lock turns its foot by at most this: a foot far from where it touched down
    # (an avatar starting off from standing) lets its toe go that far instead of twisting
    rig_toe_turn_deg: float = 20.0
    sampling: Sampling = Sampling.STEP
    lod_blend_frames: int = 12  # an avatar moved to another network fades into its output over this many
    phase_function: str = "exact"  # exact (eq. 9, 4 control points) | nearest50 | linear10
    # bf16 matrix products give every avatar the same bits whatever batch it shares
    # (fp32 kernels change with the batch size), so seeds reproduce across sessions; but a
    # CPU without bf16 units (AVX2 only) emulates them, far slower than its fp32.
    dtype: str = "auto"  # auto (bf16 where the CPU has bf16 units, else fp32) | bf16 | fp32
    # from this many rows a tick runs in two halves on both cores, one handoff a tick
    # (vinn/runtime/rows.py); smaller batches stay on one, where the handoff costs about what
    # the second core saves (and a server's event loop wants that core). bf16 rows keep
    # their bits either way.
    parallel_rows: int = 64
    # a distilled network's pass is a small share of its tick, and two halves running the
    # tick's Python at once wait on each other more than they gain below about this many
    distilled_parallel_rows: int = 256


@dataclass
class ClipConfig:
    """Whole clips: what a gait alone means, path following, limits."""

    gait_speed: dict[str, float] = field(default_factory=lambda: {"stand": 0.0, "walk": 1.3, "run": 3.2})
    arrive_radius: float = 0.4  # m: a waypoint counts as reached
    rest_speed: float = 0.05  # m/s: slower than this at the last waypoint is at rest
    rest_seconds: float = 0.5  # an open-ended path clip ends this long after coming to rest
    max_turn: float = 180.0  # degrees per second
    default_seconds: float = 10.0  # a clip asked for without a length
    max_frames: int = 60 * 600


@dataclass
class ModelConfig:
    name: str = "vinn-var1n2n3"
    network: NetworkConfig = field(default_factory=NetworkConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


PLACEMENTS = {"var1": (1,), "var2": (2,), "var3": (3,), "var1n2": (1, 2), "var1n3": (1, 3),
              "var2n3": (2, 3), "var1n2n3": (1, 2, 3)}


def _coerce(cls: type, data: dict[str, Any]) -> Any:
    """Build a dataclass from a dict, turning lists into tuples and nesting sections."""
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys: {', '.join(sorted(unknown))}")
    kw = {}
    for k, v in data.items():
        default = getattr(cls(), k)
        if is_dataclass(default):
            kw[k] = _coerce(type(default), v)
        elif isinstance(default, tuple):
            kw[k] = tuple(v)
        else:
            kw[k] = v
    return cls(**kw)


def to_dict(obj: Any) -> dict[str, Any]:
    return asdict(obj)


def load_model_config(path: str | Path) -> ModelConfig:
    with open(path, "rb") as f:
        return _coerce(ModelConfig, tomllib.load(f))


def model_config_from_dict(d: dict[str, Any]) -> ModelConfig:
    return _coerce(ModelConfig, d)


def feature_config_from_dict(d: dict[str, Any]) -> FeatureConfig:
    """Settings saved by an older version lack the conditions it did not have."""
    d = {
        "gestures": [],
        "content_gestures": {},
        "take_code": 0,
        "style_aliases": {},
        "skip_contents": [],
        "natural_contents": [],
        "gesture_joint": {},
        "jog_run_share": 1.0,
        **d,
    }
    d["content_gestures"] = {k: tuple(v) for k, v in d["content_gestures"].items()}
    d["gesture_joint"] = {k: (v[0], float(v[1]), float(v[2])) for k, v in d["gesture_joint"].items()}
    return _coerce(FeatureConfig, d)
