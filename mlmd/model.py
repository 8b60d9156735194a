"""The domain types that flow one way through the stages of a job.

Every type is a frozen dataclass. Units are SI throughout (metres, radians, seconds);
conversion to RAPID's units happens only at the wire, in the RAPID backend. Images are
numpy arrays: RGB ``uint8`` of shape (H, W, 3), depth ``uint16`` millimetres of shape
(H, W). Poses are in the robot base frame unless a name says otherwise.

The flow of one job::

    JobRequest -> Demo -> TaskLabel -> SceneCapture -> DetectedScene (+ ObservedDemo)
               -> Prompt -> ActionSequence -> Plan -> ExecutionReport
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class Pose:
    """A rigid pose: position in metres and a unit quaternion (w, x, y, z)."""

    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @staticmethod
    def from_xyz_rpy(
        xyz: tuple[float, float, float], rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> Pose:
        """Build a pose from a position and fixed-axis roll, pitch, yaw in radians."""
        r, p, y = (a / 2.0 for a in rpy)
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        q = (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )
        return Pose(tuple(float(v) for v in xyz), q)  # type: ignore[arg-type]

    @staticmethod
    def from_matrix(matrix: np.ndarray) -> Pose:
        """Build a pose from a 4x4 homogeneous transform."""
        m = np.asarray(matrix, dtype=float)
        return Pose(tuple(float(v) for v in m[:3, 3]), _quaternion_from_rotation(m[:3, :3]))  # type: ignore[arg-type]

    def rotation(self) -> np.ndarray:
        """The 3x3 rotation matrix of this pose."""
        w, x, y, z = self.quaternion
        n = math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / n, x / n, y / n, z / n
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous transform of this pose."""
        m = np.eye(4)
        m[:3, :3] = self.rotation()
        m[:3, 3] = self.position
        return m

    def yaw(self) -> float:
        """Rotation about the base z axis, for objects lying flat on the table."""
        r = self.rotation()
        return math.atan2(r[1, 0], r[0, 0])


def _quaternion_from_rotation(r: np.ndarray) -> tuple[float, float, float, float]:
    # Shepperd's method: pick the largest diagonal term for numerical stability.
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = math.sqrt(trace + 1.0) * 2
        q = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)
    if q[0] < 0:  # one canonical sign, so equal rotations compare equal
        q = tuple(-v for v in q)  # type: ignore[assignment]
    return tuple(float(v) for v in q)  # type: ignore[return-value]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels, with OpenCV's distortion coefficients."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- job inputs


@dataclass(frozen=True)
class JobRequest:
    """What an operator asked for: the job's folder and the options from its job.yaml.

    ``folder`` holds the job's input files (demo video, scene images) once the daemon
    has taken it; sources read from it. ``nouns`` are task 3's novel nouns, in the order
    the demo introduces them. ``task_override`` replaces the classifier's answer.
    ``options`` carries plugin-specific settings (a synthetic scene's seed, say).
    """

    job_id: str
    folder: Path
    nouns: tuple[str, ...] = ()
    task_override: int | None = None
    options: Mapping[str, object] = field(default_factory=dict)
    origin: str = "inbox"


@dataclass(frozen=True)
class Demo:
    """A human demonstration video, decoded lazily by the stages that need frames."""

    video: Path
    fps: float
    frame_count: int
    width: int
    height: int

    @property
    def duration_s(self) -> float:
        return self.frame_count / self.fps if self.fps > 0 else 0.0


# --------------------------------------------------------------------------- classify

#: The five video types of the paper; tasks 1 and 3 share one.
VIDEO_TYPES: tuple[str, ...] = (
    "simple_manipulation",
    "rearrange",
    "follow_motion",
    "same_shape",
    "pick_in_order_restore",
)

#: Task number (paper 3.1) to its name.
TASKS: Mapping[int, str] = {
    1: "simple_manipulation",
    2: "rearrange",
    3: "novel_noun",
    4: "follow_motion",
    5: "same_shape",
    6: "pick_in_order_restore",
}


def task_of_video_type(video_type: str, job: JobRequest) -> int:
    """The task a video type stands for in ``job``: novel nouns turn task 1 into task 3."""
    if video_type == "simple_manipulation":
        return 3 if job.nouns else 1
    for task, name in TASKS.items():
        if name == video_type:
            return task
    raise ValueError(f"unknown video type {video_type!r}; expected one of {', '.join(VIDEO_TYPES)}")


def video_type_of_task(task: int) -> str:
    """The video type a task is demonstrated with (task 3 is shown like task 1)."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}")
    return "simple_manipulation" if task == 3 else TASKS[task]


@dataclass(frozen=True)
class TaskLabel:
    """The classified task with the probability of every video type.

    ``decided_by`` says who chose the task: the classifier, the job's override, or an
    operator who confirmed or overrode an uncertain label.
    """

    task: int
    video_type: str
    probabilities: Mapping[str, float]
    decided_by: str = "classifier"

    @property
    def confidence(self) -> float:
        return float(self.probabilities.get(self.video_type, 0.0))


# --------------------------------------------------------------------------- detect


@dataclass(frozen=True)
class SceneCapture:
    """One RGB-D capture of the scene with the camera model that took it.

    ``camera_pose`` is the camera frame in the robot base frame (X_BC), OpenCV's camera
    convention: z forward along the optical axis, x right, y down in the image.
    """

    rgb: np.ndarray
    depth_mm: np.ndarray
    intrinsics: CameraIntrinsics
    camera_pose: Pose
    captured_at: float = 0.0


class Category(enum.StrEnum):
    """Table I: objects are dragged (moved by the robot) or base (containers, targets)."""

    DRAGGED = "dragged"
    BASE = "base"


@dataclass(frozen=True)
class DetectedObject:
    """One object found in the scene.

    ``box`` is (x1, y1, x2, y2) in pixels, ``pixel_centre`` (u, v); ``position`` is the
    centre of the object's top face in the robot base frame, ``height`` its height above
    the table (eq. 2; 0 for base objects), ``size`` its footprint (length, width) and
    ``yaw`` its rotation about the base z axis. ``crop`` is the image patch for prompts.
    """

    class_name: str
    category: Category
    score: float
    box: tuple[float, float, float, float]
    pixel_centre: tuple[float, float]
    position: tuple[float, float, float]
    height: float
    size: tuple[float, float]
    yaw: float
    crop: np.ndarray


@dataclass(frozen=True)
class DetectedScene:
    """The capture and everything the detector found in it."""

    capture: SceneCapture
    objects: tuple[DetectedObject, ...]

    def of_category(self, category: Category) -> tuple[DetectedObject, ...]:
        return tuple(o for o in self.objects if o.category == category)


class KeyFrameKind(enum.StrEnum):
    START = "start"  # the scene before the demonstrator's hand enters
    PAUSE = "pause"  # a still moment in between, with the scene changed since the last one
    END = "end"  # the scene after the hand has left


@dataclass(frozen=True)
class KeyFrame:
    """A still moment of the demo and what the detector found in it.

    Demo frames have no depth, so their objects lie on the table plane (height 0) and
    are located through the same calibrated camera as the scene.
    """

    index: int
    time_s: float
    kind: KeyFrameKind
    #: None only for an unread PAUSE frame as a job's record keeps it (the demo holds it)
    image: np.ndarray | None
    objects: tuple[DetectedObject, ...]


@dataclass(frozen=True)
class ObservedDemo:
    """The demo as the prompt needs it: its key frames, first START, last END.

    ``unread`` holds PAUSE frames found but not yet put through the detector (their
    ``objects`` empty): detecting them costs a job tens of milliseconds, so it waits until
    a task template or predictor that reads pauses is tried (``mlmd.runner.read_pauses``).
    """

    demo: Demo
    key_frames: tuple[KeyFrame, ...]
    unread: tuple[KeyFrame, ...] = ()

    @property
    def start(self) -> KeyFrame:
        return self.key_frames[0]

    @property
    def end(self) -> KeyFrame:
        return self.key_frames[-1]

    def pauses(self) -> tuple[KeyFrame, ...]:
        return tuple(k for k in self.key_frames if k.kind == KeyFrameKind.PAUSE)


# --------------------------------------------------------------------------- prompt


class SegmentKind(enum.StrEnum):
    TEXT = "text"
    OBJECT_IMAGE = "object_image"
    SCENE_IMAGE = "scene_image"
    NOUN = "noun"


@dataclass(frozen=True)
class PromptSegment:
    """One piece of a multimodal prompt.

    Text and nouns carry ``text``; images carry ``image``. An object image carries the
    detection it was cropped from (``object``: class, category, crop) and the index of
    that detection in the current scene (``object_index``). A scene image carries the
    objects found in it (``objects``), the object-centric tokens a VIMA-style policy reads.
    """

    kind: SegmentKind
    text: str = ""
    image: np.ndarray | None = None
    object: DetectedObject | None = None
    object_index: int | None = None
    objects: tuple[DetectedObject, ...] = ()

    @property
    def category(self) -> Category | None:
        return self.object.category if self.object is not None else None


@dataclass(frozen=True)
class Prompt:
    """A filled task template: ordered text, object images, scene images and nouns."""

    task: int
    template: str
    segments: tuple[PromptSegment, ...]

    def text(self) -> str:
        """The prompt as text, images shown as ``{kind}`` markers."""
        parts = []
        for s in self.segments:
            parts.append(s.text if s.kind in (SegmentKind.TEXT, SegmentKind.NOUN) else f"{{{s.kind}}}")
        return "".join(parts)


# --------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class PickPlace:
    """One pick-and-place step: take the object at ``pick``, put it down at ``place``.

    Poses are of the tool centre point at grasp and at release, in the base frame.
    ``object_index`` refers to the detected scene; ``target`` says what the place is
    (a container's class, a demonstrated position, the initial container).
    """

    object_index: int
    object_class: str
    pick: Pose
    place: Pose
    target: str


@dataclass(frozen=True)
class ActionSequence:
    """The predictor's answer: pick-and-place steps in execution order."""

    task: int
    steps: tuple[PickPlace, ...]
    predictor: str


@dataclass(frozen=True)
class JointTrajectory:
    """A time-parameterised joint path: ``times`` (N,), ``positions`` (N, dof) radians."""

    times: np.ndarray
    positions: np.ndarray

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0]) if len(self.times) else 0.0


@dataclass(frozen=True)
class Move:
    """A joint motion of one phase of one step (approach, grasp, lift, transfer, ...)."""

    step_index: int
    phase: str
    trajectory: JointTrajectory
    #: the tool centre point at every trajectory sample (N, 3), base frame, from the
    #: planner's forward kinematics; the safety gate checks it against the workspace.
    tcp_positions: np.ndarray | None = None


@dataclass(frozen=True)
class GripperCommand:
    """Gripper I/O ordered within the motion stream: ``closed`` grasps, open releases."""

    step_index: int
    closed: bool


PlanItem = Move | GripperCommand


@dataclass(frozen=True)
class Plan:
    """The executable plan: the steps and, in order, the moves and gripper commands.

    ``checks`` records what the planner verified (collision clearance, limits) so the
    safety gate in front of the backend can refuse a plan nobody checked.
    """

    steps: tuple[PickPlace, ...]
    items: tuple[PlanItem, ...]
    planner: str
    checks: Mapping[str, object] = field(default_factory=dict)

    def moves(self) -> tuple[Move, ...]:
        return tuple(i for i in self.items if isinstance(i, Move))

    @property
    def duration(self) -> float:
        return sum(m.trajectory.duration for m in self.moves())


# --------------------------------------------------------------------------- execute


@dataclass(frozen=True)
class ExecutionReport:
    """What the backend did: how many plan items ran, and the final object poses.

    ``completed`` is true only when every item of the plan was executed. ``final_poses``
    maps the detected object's index to its pose after the run, and ``releases`` lists
    each put-down (task 6 is judged by the order of its stops), where the backend knows
    them (a simulation does; a real robot reports none).
    """

    backend: str
    completed: bool
    items_executed: int
    items_total: int
    final_poses: Mapping[int, Pose] = field(default_factory=dict)
    detail: str = ""
    artifacts: tuple[Path, ...] = ()
    #: every put-down in order: (object index, where it came to rest), where known
    releases: tuple[tuple[int, Pose], ...] = ()
