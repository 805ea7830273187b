"""The formation in Foxglove's well-known schemas (JSON encoding), so its 3D panel shows it.

Foxglove recognises a schema by its exact name; these models follow the JSON Schemas of
foxglove-sdk (``schemas/jsonschema``) field for field, and their schemas are generated from
the same models (:func:`labctl.session.schemas.json_schema`). Topics:

* ``/tf`` — ``foxglove.FrameTransforms``: ``world`` → one frame per robot (its measured pose);
* ``/formation/poses`` — ``foxglove.PosesInFrame``: measured robot poses in ``world``;
* ``/formation/references`` — ``foxglove.PosesInFrame``: each robot's reference point χ* in
  ``world`` (leader: its set-point; follower: the front point that would hold d*, α* behind
  its leader at its present heading);
* ``/formation/scene`` — ``foxglove.SceneUpdate``: a box per robot (in its own frame), a line
  from each follower's front point to its leader's, and a sphere at each reference point.

Foxglove's schemas have no null: a robot whose pose is not finite (a mocap dropout before
any pose) is left out of a message rather than written with NaN. A pose held from an earlier
frame is shown where it was last seen. Positions are in metres, z = 0, headings as
quaternions about z.
"""

import math
from collections.abc import Mapping, Sequence
from typing import Literal, TypedDict

from labctl.session.schemas import json_schema

WORLD = "world"
NAMESPACE = "foxglove"


class Time(TypedDict):
    sec: int
    nsec: int


class Duration(TypedDict):
    sec: int
    nsec: int


class Vector3(TypedDict):
    x: float
    y: float
    z: float


class Point3(TypedDict):
    x: float
    y: float
    z: float


class Quaternion(TypedDict):
    x: float
    y: float
    z: float
    w: float


class Pose(TypedDict):
    position: Vector3
    orientation: Quaternion


class Color(TypedDict):
    r: float
    g: float
    b: float
    a: float


class KeyValuePair(TypedDict):
    key: str
    value: str


class FrameTransform(TypedDict):
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


class FrameTransforms(TypedDict):
    """An array of FrameTransform messages."""

    transforms: list[FrameTransform]


class PosesInFrame(TypedDict):
    """An array of timestamped poses in 3D space."""

    timestamp: Time
    frame_id: str
    poses: list[Pose]


class CubePrimitive(TypedDict):
    pose: Pose
    size: Vector3
    color: Color


class SpherePrimitive(TypedDict):
    pose: Pose
    size: Vector3
    color: Color


class LinePrimitive(TypedDict):
    type: Literal[0, 1, 2]
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: list[Point3]
    color: Color
    colors: list[Color]
    indices: list[int]


class SceneEntity(TypedDict):
    timestamp: Time
    frame_id: str
    id: str
    lifetime: Duration
    frame_locked: bool
    metadata: list[KeyValuePair]
    arrows: list[dict]
    cubes: list[CubePrimitive]
    spheres: list[SpherePrimitive]
    cylinders: list[dict]
    lines: list[LinePrimitive]
    triangles: list[dict]
    texts: list[dict]
    models: list[dict]


class SceneEntityDeletion(TypedDict):
    timestamp: Time
    type: Literal[0, 1]
    id: str


class SceneUpdate(TypedDict):
    """An update to the entities displayed in a 3D scene."""

    deletions: list[SceneEntityDeletion]
    entities: list[SceneEntity]


TOPIC_TF = "/tf"
TOPIC_POSES = "/formation/poses"
TOPIC_REFERENCES = "/formation/references"
TOPIC_SCENE = "/formation/scene"
MODELS: dict[str, type] = {
    TOPIC_TF: FrameTransforms,
    TOPIC_POSES: PosesInFrame,
    TOPIC_REFERENCES: PosesInFrame,
    TOPIC_SCENE: SceneUpdate,
}
SCHEMAS = {topic: json_schema(model, NAMESPACE) for topic, model in MODELS.items()}

_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_ORIGIN = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY)
_FOREVER = Duration(sec=0, nsec=0)
_LINE_LIST = 2
_ROBOT_SIZE = Vector3(x=0.2, y=0.15, z=0.08)  # a box of about a lab robot's size [m]
_MARK_SIZE = Vector3(x=0.06, y=0.06, z=0.06)
_LEADER_COLOR = Color(r=0.9, g=0.3, b=0.2, a=0.9)
_FOLLOWER_COLOR = Color(r=0.2, g=0.5, b=0.9, a=0.9)
_LINK_COLOR = Color(r=0.9, g=0.9, b=0.9, a=0.8)
_REFERENCE_COLOR = Color(r=0.2, g=0.8, b=0.3, a=0.8)


def stamp(ns: int) -> Time:
    """A Foxglove time from Unix-epoch nanoseconds."""
    return Time(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _heading(theta: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def _pose(x: float, y: float, theta: float) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=0.0), orientation=_heading(theta))


def _finite(*values: float) -> bool:
    return all(type(v) in (float, int) and math.isfinite(v) for v in values)


def _entity(ns: int, frame_id: str, entity_id: str, *, cubes: Sequence[CubePrimitive] = (),
            spheres: Sequence[SpherePrimitive] = (), lines: Sequence[LinePrimitive] = (),
            locked: bool = False) -> SceneEntity:
    return SceneEntity(timestamp=stamp(ns), frame_id=frame_id, id=entity_id, lifetime=_FOREVER,
                       frame_locked=locked, metadata=[], arrows=[], cubes=list(cubes), spheres=list(spheres),
                       cylinders=[], lines=list(lines), triangles=[], texts=[], models=[])


class FormationView:
    """Builds the Foxglove messages of a tick from labctl's own records.

    ``names``: robots in formation order; ``leader_of``: follower → its leader; ``body_of``:
    robot → mocap body name (frames may key poses by either); ``front_point_l`` [m].
    """

    def __init__(self, names: Sequence[str], leader_of: Mapping[str, str], body_of: Mapping[str, str],
                 front_point_l: float) -> None:
        self.names = list(names)
        self.leader_of = dict(leader_of)
        self.body_of = dict(body_of)
        self.l = front_point_l
        self.poses: dict[str, tuple[float, float, float]] = {}

    def see(self, poses: Mapping[str, Sequence[float | None]]) -> None:
        """Take the finite poses [x m, y m, θ rad] of a frame; others keep their last pose."""
        for name in self.names:
            p = poses.get(name, poses.get(self.body_of.get(name, name)))
            if p is not None and _finite(*p):
                self.poses[name] = (float(p[0]), float(p[1]), float(p[2]))

    def _front(self, name: str) -> tuple[float, float] | None:
        p = self.poses.get(name)
        return None if p is None else (p[0] + self.l * math.cos(p[2]), p[1] + self.l * math.sin(p[2]))

    def reference_points(self, refs: Mapping[str, Sequence[float | None]]) -> dict[str, tuple[float, float]]:
        """χ* [m] per robot from its controller's set-point (see the module docstring)."""
        out = {}
        for name in self.names:
            ref = refs.get(name)
            if ref is None or not _finite(*ref):
                continue
            leader = self.leader_of.get(name)
            if leader is None:
                out[name] = (float(ref[0]), float(ref[1]))
                continue
            chi_j, pose = self._front(leader), self.poses.get(name)
            if chi_j is None or pose is None:
                continue
            d, alpha = ref
            bearing = pose[2] - alpha  # direction from the follower's front point to its leader's
            out[name] = (chi_j[0] - d * math.cos(bearing), chi_j[1] - d * math.sin(bearing))
        return out

    def messages(self, ns: int, refs: Mapping[str, Sequence[float | None]]) -> dict[str, dict]:
        """Topic → message at Unix-epoch time ``ns`` [ns], for the poses seen so far."""
        t = stamp(ns)
        seen = [n for n in self.names if n in self.poses]
        transforms = [FrameTransform(timestamp=t, parent_frame_id=WORLD, child_frame_id=n,
                                     translation=Vector3(x=self.poses[n][0], y=self.poses[n][1], z=0.0),
                                     rotation=_heading(self.poses[n][2])) for n in seen]
        points = self.reference_points(refs)
        entities = [_entity(ns, n, f"robot/{n}", locked=True, cubes=[CubePrimitive(
            pose=_ORIGIN, size=_ROBOT_SIZE, color=_FOLLOWER_COLOR if n in self.leader_of else _LEADER_COLOR)])
            for n in seen]
        links = []
        for follower, leader in self.leader_of.items():
            a, b = self._front(follower), self._front(leader)
            if a is not None and b is not None:
                links += [Point3(x=a[0], y=a[1], z=0.0), Point3(x=b[0], y=b[1], z=0.0)]
        if links:
            entities.append(_entity(ns, WORLD, "links", lines=[LinePrimitive(
                type=_LINE_LIST, pose=_ORIGIN, thickness=0.01, scale_invariant=False, points=links,
                color=_LINK_COLOR, colors=[], indices=[])]))
        if points:
            entities.append(_entity(ns, WORLD, "references", spheres=[SpherePrimitive(
                pose=_pose(x, y, 0.0), size=_MARK_SIZE, color=_REFERENCE_COLOR) for x, y in points.values()]))
        return {
            TOPIC_TF: FrameTransforms(transforms=transforms),
            TOPIC_POSES: PosesInFrame(timestamp=t, frame_id=WORLD, poses=[_pose(*self.poses[n]) for n in seen]),
            TOPIC_REFERENCES: PosesInFrame(timestamp=t, frame_id=WORLD, poses=[
                _pose(x, y, self.poses.get(n, (0.0, 0.0, 0.0))[2]) for n, (x, y) in points.items()]),
            TOPIC_SCENE: SceneUpdate(deletions=[], entities=entities),
        }
