"""Foxglove channels for the log and the live bridge (`cellrt live`, cellrt/live.py).

Besides one channel per bus key with the message's own jsonschema (what the recorder writes),
state transitions, faults, RLS updates and job ends also go on `cell/<id>/foxglove/log` as
`foxglove.Log`, and the measured strip (markers, edges and midline in the coupon frame, metres)
on `cell/<id>/foxglove/strip` as `foxglove.SceneUpdate`, so the strip can be watched in 3D (with
the job's target, from its plan, beside it); operator events also go to the log channel. The
same mapping feeds the recorder and `cellrt live`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cellrt import messages as m
from cellrt import topics
from cellrt.errors import BadInput
from cellrt.machine import State

# Only the parts of Foxglove's well-known schemas that we fill in (field names as published).


def _obj(props: dict[str, Any], title: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": props, "required": list(props)}
    if title:
        out["title"] = title
    return out


_NUM = {"type": "number"}
_TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, "time")
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, "foxglove.Vector3")
_POINT3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, "foxglove.Point3")
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, "foxglove.Quaternion")
_POSE = _obj({"position": _VEC3, "orientation": _QUAT}, "foxglove.Pose")
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}, "foxglove.Color")
_SPHERE = _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR}, "foxglove.SpherePrimitive")
_LINE = _obj({
    "type": {"title": "foxglove.LineType", "oneOf": [{"title": t, "const": i} for i, t in enumerate(("LINE_STRIP", "LINE_LOOP", "LINE_LIST"))]},
    "pose": _POSE, "thickness": _NUM, "scale_invariant": {"type": "boolean"},
    "points": {"type": "array", "items": _POINT3}, "color": _COLOR,
    "colors": {"type": "array", "items": _COLOR}, "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
}, "foxglove.LinePrimitive")
_TEXT = _obj({"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _NUM, "scale_invariant": {"type": "boolean"},
              "color": _COLOR, "text": {"type": "string"}}, "foxglove.TextPrimitive")
_ENTITY = {
    "title": "foxglove.SceneEntity", "type": "object",
    "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
        "lifetime": _obj({"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, "duration"),
        "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": _obj({"key": {"type": "string"}, "value": {"type": "string"}}, "foxglove.KeyValuePair")},
        "spheres": {"type": "array", "items": _SPHERE}, "lines": {"type": "array", "items": _LINE},
        "texts": {"type": "array", "items": _TEXT},
    },
    "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata"],
}
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log", "description": "A log message", "type": "object",
    "properties": {
        "timestamp": _TIME,
        "level": {"title": "foxglove.LogLevel", "oneOf": [{"title": t, "const": i} for i, t in
                                                          enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
        "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}
SCENE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate", "description": "An update to the entities displayed in a 3D scene", "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": _obj({"timestamp": _TIME, "type": {"oneOf": [{"const": 0}, {"const": 1}]},
                                                      "id": {"type": "string"}}, "foxglove.SceneEntityDeletion")},
        "entities": {"type": "array", "items": _ENTITY},
    },
    "required": ["deletions", "entities"],
}
FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {"foxglove.Log": LOG_SCHEMA, "foxglove.SceneUpdate": SCENE_SCHEMA}
INFO, WARNING, ERROR = 2, 3, 4
FRAME = "coupon"  # the scene's frame: the coupon frame of cellrt.geometry, in metres


@dataclass(frozen=True)
class ChannelSpec:
    """One channel as the log and the live bridge declare it."""

    topic: str
    schema_name: str
    schema: bytes  # jsonschema
    message_encoding: str = "json"


def channel_spec(key: str, type_name: str) -> ChannelSpec:
    """A bus key's channel: what `recorder.McapSink` writes for it (name cellrt.<Type>, its jsonschema)."""
    if type_name in FOXGLOVE_SCHEMAS:
        return ChannelSpec(key, type_name, json.dumps(FOXGLOVE_SCHEMAS[type_name]).encode())
    cls = m.MESSAGE_TYPES.get(type_name)
    if cls is None:
        generic = {"type": "object", "title": "unknown", "description": "a payload of unknown type"}
        return ChannelSpec(key, "cellrt.Unknown", json.dumps(generic).encode())
    return ChannelSpec(key, f"cellrt.{cls.__name__}", json.dumps(m.json_schema(cls)).encode())


@dataclass(frozen=True)
class FoxgloveMessage:
    topic: str
    schema_name: str  # a key of FOXGLOVE_SCHEMAS
    data: bytes


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _log(cell: str, ns: int, level: int, node: str, text: str) -> FoxgloveMessage:
    msg = {"timestamp": _time(ns), "level": level, "message": text, "name": node, "file": "", "line": 0}
    return FoxgloveMessage(f"cell/{cell}/foxglove/log", "foxglove.Log", json.dumps(msg).encode())


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _line(points_mm: Any, color: dict[str, float], thickness: float) -> dict[str, Any]:
    pts = [{"x": float(p[0]) / 1e3, "y": float(p[1]) / 1e3, "z": float(p[2]) / 1e3} for p in points_mm]
    return {"type": 0, "pose": _IDENTITY, "thickness": thickness, "scale_invariant": False, "points": pts,
            "color": color, "colors": [], "indices": []}


def _spheres(points_mm: Any, color: dict[str, float], size_m: float) -> list[dict[str, Any]]:
    return [{"pose": {"position": {"x": float(p[0]) / 1e3, "y": float(p[1]) / 1e3, "z": float(p[2]) / 1e3},
                      "orientation": _IDENTITY["orientation"]},
             "size": {"x": size_m, "y": size_m, "z": size_m}, "color": color} for p in points_mm]


def strip_entities(markers: Sequence[m.Marker], ns: int, entity_id: str, label: str,
                   deflection_mm: Sequence[float] | None = None,
                   target_mm: Sequence[float] | None = None) -> list[dict[str, Any]]:
    """The strip in the coupon frame: markers (spheres), both edges and the midline (lines), and
    the job's target (a green line along the same midline, at the target's deflection).

    [] when the markers make no coupon frame (occluded reference markers)."""
    import numpy as np

    from cellrt import geometry

    try:
        mid = geometry.midline(markers)
    except BadInput:
        return []
    seen = geometry.visible_markers(markers)
    marker_pts = geometry.to_coupon(mid.world_from_coupon, np.stack(list(seen.values()))) if seen else []
    midline = mid.points_mm.copy()
    if deflection_mm is not None:
        midline[:, 2] = np.asarray(deflection_mm, dtype=float)
    lines = [_line(midline, _rgba(1.0, 0.45, 0.0), 0.004)]
    if target_mm is not None and len(target_mm) == len(midline):
        target = mid.points_mm.copy()
        target[:, 2] = np.asarray(target_mm, dtype=float)
        lines.append(_line(target, _rgba(0.1, 0.8, 0.2), 0.003))
    for edge in (mid.left_mm, mid.right_mm):
        ok = edge[np.isfinite(edge[:, 0])]
        if len(ok) >= 2:
            lines.append(_line(ok, _rgba(0.6, 0.6, 0.65), 0.002))
    tip = midline[-1]
    texts = [{"pose": {"position": {"x": float(tip[0]) / 1e3, "y": float(tip[1]) / 1e3 + 0.02, "z": float(tip[2]) / 1e3},
                       "orientation": _IDENTITY["orientation"]},
              "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": _rgba(1, 1, 1), "text": label}]
    return [{
        "timestamp": _time(ns), "frame_id": FRAME, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False, "metadata": [{"key": "source", "value": label}],
        "spheres": _spheres(marker_pts, _rgba(0.2, 0.6, 1.0), 0.008), "lines": lines, "texts": texts,
    }]


class FoxgloveMapper:
    """Bus samples -> the extra Foxglove messages. Live marker frames are thinned to `scene_period_s`
    (decided before decoding, so a fast Vicon stream costs nothing between scenes)."""

    def __init__(self, scene_period_s: float = 0.1) -> None:
        self.scene_period_ns = int(scene_period_s * 1e9)
        self._next_scene_ns = 0
        self.target_mm: list[float] | None = None  # the running job's target, from its plan

    def map(self, key: str, type_name: str, payload: bytes, recv_ns: int) -> list[FoxgloveMessage]:
        parts = key.split("/")
        if len(parts) != 4 or parts[0] != topics.ROOT:
            return []
        cell = parts[1]
        if type_name == "MarkerFrame":
            if recv_ns < self._next_scene_ns:
                return []
            self._next_scene_ns = recv_ns + self.scene_period_ns
        elif type_name not in ("StateTransition", "Fault", "RlsUpdate", "JobEnd", "Snapshot", "OperatorEvent",
                               "JobMetadata"):
            return []
        if type_name == "Snapshot" and not key.endswith("/runtime/measured"):
            return []
        cls = m.MESSAGE_TYPES[type_name]
        try:
            msg = m.decode(payload, cls, where=key)
        except BadInput:
            return []
        if isinstance(msg, m.JobMetadata):
            self.target_mm = _target_of(msg)
            return []
        return _messages_for(cell, msg, self.target_mm)


def _target_of(job: m.JobMetadata) -> list[float] | None:
    """The target deflection of the job's stored plan (parsed as TOML, never executed)."""
    from cellrt import plan as planlib

    try:
        plan = planlib.loads(job.plan_toml, where="JobMetadata.plan_toml")
    except BadInput:
        return None
    return list(plan.target.deflection_mm) if plan.target.deflection_mm else None


def _messages_for(cell: str, msg: m.Message, target_mm: list[float] | None = None) -> list[FoxgloveMessage]:
    ns = msg.stamp_ns
    if isinstance(msg, m.OperatorEvent):
        from cellrt.progress import operator_line

        return [_log(cell, ns, WARNING, topics.OPERATOR, operator_line(msg))]
    if isinstance(msg, m.StateTransition):
        level = ERROR if msg.dest == State.FAULT else WARNING if msg.dest in (State.PAUSED, State.ABORTED) else INFO
        return [_log(cell, ns, level, topics.RUNTIME, f"cycle {msg.cycle}: {msg.source} -> {msg.dest} "
                     f"({msg.trigger}, {msg.elapsed_ms:.1f} ms in {msg.source})")]
    if isinstance(msg, m.Fault):
        text = f"{msg.severity} in {msg.state or '?'}: {msg.cause}" + (f" ({msg.detail})" if msg.detail else "")
        return [_log(cell, ns, ERROR if msg.severity == "fault" else WARNING, msg.node, text)]
    if isinstance(msg, m.RlsUpdate):
        return [_log(cell, ns, INFO, topics.RUNTIME, f"cycle {msg.cycle}: RLS update of B ({msg.trigger}, "
                     f"prediction off {msg.max_error_mm:.2f} mm)")]
    if isinstance(msg, m.JobEnd):
        fin = "" if msg.final_max_error_mm is None else f", final max error {msg.final_max_error_mm:.2f} mm"
        return [_log(cell, ns, INFO if msg.outcome == "done" else ERROR, topics.RUNTIME,
                     f"job {msg.job_id} {msg.outcome} after {msg.cycles} cycles{fin}" + (f": {msg.detail}" if msg.detail else ""))]
    if isinstance(msg, m.Snapshot):
        ents = strip_entities(msg.markers, ns, "strip", f"cycle {msg.cycle}", msg.deflection_mm, target_mm)
        ents += strip_entities(msg.markers, ns, f"cycle-{msg.cycle}", f"cycle {msg.cycle}", msg.deflection_mm)
        return [_scene(cell, ents)] if ents else []
    if isinstance(msg, m.MarkerFrame):
        ents = strip_entities(msg.markers, ns, "strip", f"frame {msg.frame_number}", target_mm=target_mm)
        return [_scene(cell, ents)] if ents else []
    return []


def _scene(cell: str, entities: list[dict[str, Any]]) -> FoxgloveMessage:
    return FoxgloveMessage(f"cell/{cell}/foxglove/strip", "foxglove.SceneUpdate",
                           json.dumps({"deletions": [], "entities": entities}).encode())
