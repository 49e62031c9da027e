"""What Foxglove shows of a run: its well-known schemas, derived from the tick records.

The log and the live view (relsvc/io/live.py) carry, beside the tick record and the events:
- /tf (foxglove.FrameTransform): enu -> world (the fixed display frame: NED shown z-up),
  world -> body (p_WB, q_WB), world -> object (p_WC, q_WC) and object -> reference (the
  desired pose of B in C: P_d, R_d), at TF_HZ. The enu transform goes with every batch, so a
  player that seeks anywhere has it (sent once at the start, it was missing at playback);
- /relsvc/pose/vehicle, /relsvc/pose/object (foxglove.PoseInFrame in "world") and
  /relsvc/pose/reference (in "object"), at TF_HZ;
- /relsvc/scene (foxglove.SceneUpdate): the reference path over one period and a marker of the
  object, both in "object" and locked to it, every SCENE_PERIOD_S and at once when a
  reference command changes the path.
All of it is derived from the tick records and the events by `FoxgloveView.messages`, which
the recorder's writer thread and the live view's thread call: the control loop only hands
over the tick record it writes anyway. The timestamps in these messages are the log time of
the tick they come from (wall-clock Unix ns, relsvc/logclock.py), as Foxglove expects.

The schemas are JSON schemas named by their title (schema encoding `jsonschema`, message
encoding `json`), with the fields of Foxglove's own definitions that relsvc fills in.
"""
from __future__ import annotations

import math

from relsvc.core.so3 import quat_of9, r9
from relsvc.logs.topics import TICK_TOPIC, TOPIC_EVENT

FRAME_W, FRAME_B, FRAME_C, FRAME_ENU, FRAME_REF = "world", "body", "object", "enu", "reference"
TOPIC_TF = "/tf"
TOPIC_POSE_VEHICLE = "/relsvc/pose/vehicle"
TOPIC_POSE_OBJECT = "/relsvc/pose/object"
TOPIC_POSE_REFERENCE = "/relsvc/pose/reference"
TOPIC_SCENE = "/relsvc/scene"

TF_HZ = 20.0             # transforms and poses: smooth to the eye, a fifth of the ticks at 100 Hz
SCENE_PERIOD_S = 1.0     # the path again: a player seeking or a client connecting finds it soon
PATH_POINTS = 240        # per period of the reference
OBJECT_SIZE_M = (0.6, 0.4, 0.3)

# R_enu_ned = [[0,1,0],[1,0,0],[0,0,-1]]: 180 degrees about (1,1,0)/sqrt(2); (w, x, y, z)
Q_ENU_NED = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)


# -- schemas ------------------------------------------------------------------------------------

def _obj(title: str | None, props: dict, required=None, description: str = "") -> dict:
    d: dict = {"type": "object", "properties": props, "required": list(props) if required is None else required}
    if title:
        d["title"] = title
    if description:
        d["description"] = description
    return d


_NUM = {"type": "number"}
_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration",
             "properties": {"sec": {"type": "integer"},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = _obj("foxglove.Vector3", {k: _NUM for k in "xyz"})
_POINT3 = _obj("foxglove.Point3", {k: _NUM for k in "xyz"})
_QUAT = _obj("foxglove.Quaternion", {k: _NUM for k in "xyzw"})
_COLOR = _obj("foxglove.Color", {k: _NUM for k in "rgba"})
_POSE = _obj("foxglove.Pose", {"position": _VEC3, "orientation": _QUAT})

FRAME_TRANSFORM_SCHEMA = _obj("foxglove.FrameTransform", {
    "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
    "translation": _VEC3, "rotation": _QUAT}, description="A transform between two reference frames in 3D space")

POSE_IN_FRAME_SCHEMA = _obj("foxglove.PoseInFrame", {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
    description="A timestamped pose for an object or reference frame in 3D space")

_LINE = _obj("foxglove.LinePrimitive", {
    "type": {"title": "foxglove.LineType", "oneOf": [{"title": "LINE_STRIP", "const": 0},
                                                     {"title": "LINE_LOOP", "const": 1},
                                                     {"title": "LINE_LIST", "const": 2}]},
    "pose": _POSE, "thickness": _NUM, "scale_invariant": {"type": "boolean"},
    "points": {"type": "array", "items": _POINT3}, "color": _COLOR,
    "colors": {"type": "array", "items": _COLOR}, "indices": {"type": "array", "items": {"type": "integer"}}})
_CUBE = _obj("foxglove.CubePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR})
_ARROW = _obj("foxglove.ArrowPrimitive", {"pose": _POSE, "shaft_length": _NUM, "shaft_diameter": _NUM,
                                          "head_length": _NUM, "head_diameter": _NUM, "color": _COLOR})
_ENTITY = _obj("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _DURATION,
    "frame_locked": {"type": "boolean"},
    "metadata": {"type": "array", "items": _obj("foxglove.KeyValuePair", {"key": {"type": "string"},
                                                                         "value": {"type": "string"}})},
    "arrows": {"type": "array", "items": _ARROW}, "cubes": {"type": "array", "items": _CUBE},
    # relsvc draws no spheres, cylinders, triangles, texts or models: always empty lists
    **{k: {"type": "array", "maxItems": 0} for k in ("spheres", "cylinders", "triangles", "texts", "models")},
    "lines": {"type": "array", "items": _LINE}},
    required=["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
              "spheres", "cylinders", "lines", "triangles", "texts", "models"])
SCENE_UPDATE_SCHEMA = _obj("foxglove.SceneUpdate", {
    "deletions": {"type": "array", "items": _obj("foxglove.SceneEntityDeletion", {
        "timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1]}, "id": {"type": "string"}})},
    "entities": {"type": "array", "items": _ENTITY}},
    description="An update to the entities displayed in a 3D scene")

TOPICS = {TOPIC_TF: FRAME_TRANSFORM_SCHEMA, TOPIC_POSE_VEHICLE: POSE_IN_FRAME_SCHEMA,
          TOPIC_POSE_OBJECT: POSE_IN_FRAME_SCHEMA, TOPIC_POSE_REFERENCE: POSE_IN_FRAME_SCHEMA,
          TOPIC_SCENE: SCENE_UPDATE_SCHEMA}


# -- messages -----------------------------------------------------------------------------------

def stamp(t_ns: int) -> dict:
    t_ns = int(t_ns)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _xyz(p) -> dict:
    x, y, z = (float(v) for v in p)
    return {"x": x, "y": y, "z": z}


def _xyzw(q_wxyz) -> dict:
    w, x, y, z = (float(v) for v in q_wxyz)
    return {"x": x, "y": y, "z": z, "w": w}


def frame_transform(t_ns: int, parent: str, child: str, p, q_wxyz) -> dict:
    """foxglove.FrameTransform: the pose of `child` in `parent` (translation = child's origin in
    parent, rotation = child's orientation in parent; our quaternions are (w, x, y, z)).
    For W -> B pass p_WB and q_WB (R_WB maps B into W)."""
    return {"timestamp": stamp(t_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": _xyz(p), "rotation": _xyzw(q_wxyz)}


def pose_in_frame(t_ns: int, frame: str, p, q_wxyz) -> dict:
    return {"timestamp": stamp(t_ns), "frame_id": frame,
            "pose": {"position": _xyz(p), "orientation": _xyzw(q_wxyz)}}


def enu_transform(t_ns: int) -> dict:
    """The fixed enu -> world (NED) transform: Foxglove's 3D panel shows world z-up from "enu"."""
    return frame_transform(t_ns, FRAME_ENU, FRAME_W, (0.0, 0.0, 0.0), Q_ENU_NED)


def _color(r, g, b, a=1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _entity(t_ns: int, eid: str, **prims) -> dict:
    e = {"timestamp": stamp(t_ns), "frame_id": FRAME_C, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": True, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
         "lines": [], "triangles": [], "texts": [], "models": []}
    e.update(prims)
    return e


def reference_path(reference, n: int = PATH_POINTS) -> list:
    """P_d over one period of the reference (in {C}); a reference without a period (hold) is
    its one point."""
    period = getattr(reference, "period_s", None)
    times = [0.0] if not period else [period * k / n for k in range(n + 1)]
    return [tuple(float(v) for v in reference.sample(t).P_d) for t in times]


def scene_update(t_ns: int, path: list) -> dict:
    """The reference path (a line in {C}) and the object (a box at C's origin with an arrow
    along its x axis), both locked to the object frame."""
    line = {"type": 0, "pose": _IDENTITY, "thickness": 0.05, "scale_invariant": False,
            "points": [_xyz(p) for p in path], "color": _color(0.1, 0.8, 0.3), "colors": [], "indices": []}
    box = {"pose": _IDENTITY, "size": _xyz(OBJECT_SIZE_M), "color": _color(1.0, 0.55, 0.0, 0.8)}
    arrow = {"pose": _IDENTITY, "shaft_length": 0.6, "shaft_diameter": 0.05, "head_length": 0.2,
             "head_diameter": 0.12, "color": _color(1.0, 0.2, 0.1)}
    return {"deletions": [], "entities": [_entity(t_ns, "reference_path", lines=[line]),
                                          _entity(t_ns, "object", cubes=[box], arrows=[arrow])]}


class FoxgloveView:
    """The Foxglove messages of a run, from its records in time order. `references` is the
    run's ReferenceConfig (its build(kind, params) makes the path of a reference command),
    `rate_hz` the control rate. Transforms go with the first tick TF_HZ's period after the
    last ones (in the log: every fifth tick at 100 Hz; live: every tick sent at 20 Hz or less)."""

    def __init__(self, references, rate_hz: float):
        self._references = references
        self._path = reference_path(references.build())
        half_tick = 0.5e9 / rate_hz
        self._tf_ns = 1e9 / TF_HZ - half_tick
        self._scene_ns = SCENE_PERIOD_S * 1e9 - half_tick
        self._last_tf = self._last_scene = None

    def messages(self, topic: str, t_ns: int, data) -> list:
        """(topic, message) pairs to write beside the record `data` of `topic` at log time t_ns."""
        if not isinstance(data, dict):
            return []
        if topic == TOPIC_EVENT:
            d = data.get("detail")
            if data.get("kind") == "command" and isinstance(d, dict) and isinstance(d.get("kind"), str):
                try:            # an accepted reference command: the daemon flies it from now
                    self._path = reference_path(self._references.build(d["kind"], d.get("params") or None))
                    self._last_scene = None
                except Exception:   # the daemon built it, so it builds here: nothing to draw otherwise
                    pass
            return []
        if topic != TICK_TOPIC or not isinstance(data.get("seq"), int):
            return []
        out = []
        if self._last_scene is None or t_ns - self._last_scene >= self._scene_ns:
            out.append((TOPIC_SCENE, scene_update(t_ns, self._path)))
            self._last_scene = t_ns
        if self._last_tf is not None and t_ns - self._last_tf < self._tf_ns:
            return out
        self._last_tf = t_ns
        out.append((TOPIC_TF, enu_transform(t_ns)))
        est = data.get("estimate")
        if isinstance(est, dict) and est.get("ready"):
            out += [(TOPIC_TF, frame_transform(t_ns, FRAME_W, FRAME_B, est["p_WB"], est["q_WB"])),
                    (TOPIC_TF, frame_transform(t_ns, FRAME_W, FRAME_C, est["p_WC"], est["q_WC"])),
                    (TOPIC_POSE_VEHICLE, pose_in_frame(t_ns, FRAME_W, est["p_WB"], est["q_WB"])),
                    (TOPIC_POSE_OBJECT, pose_in_frame(t_ns, FRAME_W, est["p_WC"], est["q_WC"]))]
        ref = data.get("reference")
        if isinstance(ref, dict) and ref.get("P_d") is not None and ref.get("R_d") is not None:
            q = quat_of9(r9(ref["R_d"]))
            out += [(TOPIC_TF, frame_transform(t_ns, FRAME_C, FRAME_REF, ref["P_d"], q)),
                    (TOPIC_POSE_REFERENCE, pose_in_frame(t_ns, FRAME_C, ref["P_d"], q))]
        return out
