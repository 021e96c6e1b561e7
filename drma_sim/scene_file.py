"""Scene files: a scene as a versioned TOML document (format in ``docs/scenes.md``).

``load_scene_file(path, desc)`` reads, checks and builds a :class:`~drma_sim.scenes.Scene`;
``save_scene_file(scene, path)`` writes one (the built-in scenes, the task families, or a
scene read from a file). The file holds what a user can know about a table — objects, their
poses and who may handle them, locations with surface height and capacity, fixtures, the
goal, the rules, the step limit — and never the robot's reach: ``reachable_by`` is computed
by inverse kinematics when the file is loaded, so a file stays true when the robot changes.

Every problem is refused with :class:`~drma_sim.errors.SceneFileError` (reading: not TOML, wrong
format or version, a missing, misspelt or mistyped field) or
:class:`~drma_sim.errors.InvalidSceneError` (the table cannot exist or cannot be solved); the
message starts with the file name and names the entry.

Whether a goal can be reached is not this package's knowledge: the skill model and its
search live in ``drma_agents``, which ``drma_sim`` does not import (SPEC §2). The caller
passes a :class:`Solver` (the composition root passes ``drma_agents.solvable.search_optimum``)
or ``None`` to skip the check.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from pathlib import Path
from typing import Any, Protocol

from drma_hw.description import RobotDescription, SIDES
from drma_hw.scene import SceneLayout

from . import scene_model as sm
from .errors import InvalidSceneError, SceneFileError
from .scene_spec import FixtureSpec, LocationSpec, ObjectSpec, Reach, RopeModel, SceneSpec
from .scenes import Scene, realise

FORMAT = "drma-scene"
VERSION = 1
DIGITS = 6  # decimals written for lengths (1 µm) and angles


class Solver(Protocol):
    """How many steps a scene needs: ``solver(layout, limit) -> fewest steps to the goal, or
    None if none within limit`` (e.g. ``drma_agents.solvable.search_optimum``, or
    ``drma_agents.solvable.ValidatedSearch(desc)`` which also validates the optimal plan)."""

    def __call__(self, layout: SceneLayout, limit: int, /) -> int | None: ...


_TOP = (
    "format",
    "version",
    "name",
    "task",
    "seed",
    "max_steps",
    "step_limit",
    "rules",
    "coupled",
    "goal",
    "locations",
    "objects",
    "fixtures",
    "rope",
    "source",
)
_LOCATION = {"name": str, "kind": str, "center": list, "size": list, "surface": float, "capacity": int, "description": str}
_OBJECT = {
    "name": str,
    "kind": str,
    "shape": str,
    "size": list,
    "position": list,
    "yaw": float,
    "location": str,
    "handled_by": list,
    "mass": float,
    "color": list,
    "description": str,
}
_FIXTURE = {"name": str, "center": list, "size": list, "color": list}
_ROPE = {"ends": list, "segments": int, "radius": float, "mass": float, "stiffness": float, "damping": float}
_REQUIRED = {
    "location": ("name", "center", "size"),
    "object": ("name", "kind", "shape", "size", "position", "location"),
    "fixture": ("name", "center", "size"),
    "rope": ("ends",),
}


def file_digest(text: str | bytes) -> str:
    """SHA-256 of a scene file's bytes (recorded in transcripts of runs made on a file)."""
    return hashlib.sha256(text.encode("utf-8") if isinstance(text, str) else text).hexdigest()


# --------------------------------------------------------------------------- reading
class _Reader:
    """Typed field access that names the entry in every error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, entry: str, why: str) -> SceneFileError:
        return SceneFileError(f"{self.source}: {entry}: {why}", entry)

    def table(self, data: Any, entry: str, fields: dict[str, type], required: tuple[str, ...]) -> dict[str, Any]:
        if not isinstance(data, dict):
            raise self.fail(entry, f"expected a table, got {type(data).__name__}")
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise self.fail(entry, f"unknown field {unknown[0]!r} (fields: {', '.join(fields)})")
        missing = [k for k in required if k not in data]
        if missing:
            raise self.fail(entry, f"missing field {missing[0]!r}")
        for key, kind in fields.items():
            if key in data:
                data[key] = self.typed(data[key], kind, f"{entry}: field {key!r}")
        return data

    def typed(self, value: Any, kind: type, entry: str) -> Any:
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise SceneFileError(f"{self.source}: {entry}: expected a number, got {value!r}", entry)
            return float(value)
        if kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise SceneFileError(f"{self.source}: {entry}: expected an integer, got {value!r}", entry)
            return value
        if not isinstance(value, kind):
            raise SceneFileError(f"{self.source}: {entry}: expected {kind.__name__ if kind is not list else 'an array'}, got {value!r}", entry)
        return value

    def numbers(self, value: list, n: int | tuple[int, ...], entry: str) -> tuple[float, ...]:
        counts = (n,) if isinstance(n, int) else n
        if len(value) not in counts or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            raise SceneFileError(f"{self.source}: {entry}: expected {' or '.join(map(str, counts))} numbers, got {value!r}", entry)
        return tuple(float(v) for v in value)

    def strings(self, value: Any, entry: str) -> tuple[str, ...]:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise SceneFileError(f"{self.source}: {entry}: expected an array of strings, got {value!r}", entry)
        return tuple(value)


def parse_scene(text: str, desc: RobotDescription, source: str = "<scene>") -> SceneSpec:
    """A scene file's text as a :class:`SceneSpec` (read and type-checked, not yet realised).

    Raises:
        SceneFileError: naming the entry that cannot be read.
    """
    r = _Reader(source)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneFileError(f"{source}: not a valid TOML file: {exc}", "file") from None
    if data.get("format") != FORMAT:
        raise r.fail("format", f"expected format = {FORMAT!r} at the top of the file, got {data.get('format')!r}")
    if data.get("version") != VERSION:
        raise r.fail("version", f"this program reads version {VERSION} scene files, the file says {data.get('version')!r}")
    top = r.table(data, "file", {k: object for k in _TOP}, ("name", "task", "goal", "locations", "objects"))
    name = r.typed(top["name"], str, "name")
    task = r.typed(top["task"], str, "task")
    seed = r.typed(top.get("seed", 0), int, "seed")
    max_steps = r.typed(top.get("max_steps", 10), int, "max_steps")
    rules = r.strings(top.get("rules", []), "rules")
    coupled = tuple(r.strings(g, "coupled") for g in r.typed(top.get("coupled", []), list, "coupled"))
    goal_t = r.typed(top["goal"], dict, "goal")
    goal = {str(k): r.typed(v, str, f"goal {k!r}") for k, v in goal_t.items()}
    table_top = sm.table_top(desc)

    locations = []
    for i, raw in enumerate(r.typed(top["locations"], list, "locations")):
        entry = f"location {raw.get('name')!r}" if isinstance(raw, dict) and "name" in raw else f"locations[{i}]"
        t = r.table(raw, entry, _LOCATION, _REQUIRED["location"])
        cx, cy = r.numbers(t["center"], 2, f"{entry}: center")
        size = r.numbers(t["size"], 2, f"{entry}: size")
        locations.append(
            LocationSpec(t["name"], (cx, cy, table_top + t.get("surface", 0.0)), size, t.get("kind", "area"), t.get("description", ""), t.get("capacity"))
        )
    loc_z = {loc.name: loc.center[2] for loc in locations}

    objects = []
    for i, raw in enumerate(r.typed(top["objects"], list, "objects")):
        entry = f"object {raw.get('name')!r}" if isinstance(raw, dict) and "name" in raw else f"objects[{i}]"
        t = r.table(raw, entry, _OBJECT, _REQUIRED["object"])
        size = r.numbers(t["size"], (1, 2, 3), f"{entry}: size")
        x, y = r.numbers(t["position"], 2, f"{entry}: position")
        if t["location"] not in loc_z:
            raise r.fail(entry, f"it starts in location {t['location']!r}, which the file does not define")
        shape = t["shape"]
        height = size[1] if shape == "cylinder" and len(size) == 2 else size[2] if shape == "box" and len(size) == 3 else 2 * size[0]
        rgba = r.numbers(t["color"], 4, f"{entry}: color") if "color" in t else (0.8, 0.8, 0.8, 1.0)
        objects.append(
            ObjectSpec(
                t["name"],
                t["kind"],
                shape,
                size,
                (x, y, loc_z[t["location"]] + height / 2),
                t["location"],
                r.strings(t.get("handled_by", list(SIDES)), f"{entry}: handled_by"),
                t.get("description", ""),
                t.get("mass", 0.05),
                rgba,
                t.get("yaw", 0.0),
            )
        )

    fixtures = []
    for i, raw in enumerate(r.typed(top.get("fixtures", []), list, "fixtures")):
        entry = f"fixture {raw.get('name')!r}" if isinstance(raw, dict) and "name" in raw else f"fixtures[{i}]"
        t = r.table(raw, entry, _FIXTURE, _REQUIRED["fixture"])
        cx, cy = r.numbers(t["center"], 2, f"{entry}: center")
        size = r.numbers(t["size"], 3, f"{entry}: size")
        if min(size) <= 0:
            raise r.fail(entry, f"size {list(size)} must be positive")
        rgba = r.numbers(t["color"], 4, f"{entry}: color") if "color" in t else (0.45, 0.45, 0.55, 1.0)
        fixtures.append(FixtureSpec(t["name"], (cx, cy, table_top + size[2] / 2), size, rgba))  # fixtures stand on the table

    rope = None
    if "rope" in top:
        t = r.table(top["rope"], "rope", _ROPE, _REQUIRED["rope"])
        ends = r.strings(t["ends"], "rope: ends")
        if len(ends) != 2:
            raise r.fail("rope", f"ends must name the two end objects, got {list(ends)}")
        rope = RopeModel(
            (ends[0], ends[1]),
            t.get("segments", RopeModel.segments),
            t.get("radius", 0.008),
            t.get("mass", 0.06),
            t.get("stiffness", 0.02),
            t.get("damping", 0.002),
        )
    extra: dict[str, Any] = {"source": dict(r.typed(top.get("source", {}), dict, "source"))}
    if "step_limit" in top:
        extra["step_limit"] = r.typed(top["step_limit"], str, "step_limit")
    return SceneSpec(name, task, tuple(locations), tuple(objects), goal, coupled, rules, max_steps, tuple(fixtures), rope, seed, extra)


def load_scene_file(path: str | Path, desc: RobotDescription, *, solver: Solver | None, reach: Reach | None = None) -> Scene:
    """Read, check and build the scene in ``path``.

    ``solver``: checks that the goal is reachable within the file's ``max_steps`` (a file
    that is not is refused); ``None`` skips the check, e.g. for a file whose optimum is known.

    Raises:
        SceneFileError: the file cannot be read (not TOML, format, fields).
        InvalidSceneError: the scene cannot exist or cannot be solved; names the entry.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneFileError(f"cannot read scene file {path}: {exc}", "file") from None
    return scene_from_text(text, desc, str(path), solver=solver, reach=reach)


def scene_from_text(text: str, desc: RobotDescription, source: str = "<scene>", *, solver: Solver | None, reach: Reach | None = None) -> Scene:
    """:func:`load_scene_file` on a file's text (``source`` names it in messages)."""
    spec = parse_scene(text, desc, source)
    spec.extra["scene_file"] = {"path": source, "sha256": file_digest(text)}
    try:
        scene = realise(spec, desc, reach)
    except SceneFileError:
        raise
    except InvalidSceneError as exc:
        raise InvalidSceneError(f"{source}: {exc}", exc.entry) from None
    if solver is not None:
        check_solvable(scene.layout, solver, source)
    return scene


def check_solvable(layout: SceneLayout, solver: Solver, source: str) -> int:
    """The optimum of ``layout`` within its step limit; raises if there is none."""
    steps = solver(layout, layout.max_steps)
    if steps is None:
        raise InvalidSceneError(
            f"{source}: max_steps: the goal cannot be reached within max_steps = {layout.max_steps} steps "
            "(no plan found by the search over the skills); raise max_steps or change the goal",
            "max_steps",
        )
    return steps


def resolve_scene(scene: "Scene | str | Path", desc: RobotDescription, seed: int = 0, *, solver: Solver | None) -> Scene:
    """A scene reference as a built scene: a :class:`Scene` as it is, a built-in name (placed
    by ``seed``), or the path of a scene file (checked on loading, by ``solver`` too unless
    it is None)."""
    from .scenes import SCENE_NAMES, build_scene

    if isinstance(scene, Scene):
        return scene
    if str(scene) in SCENE_NAMES:
        return build_scene(str(scene), desc, seed)
    return load_scene_file(scene, desc, solver=solver)


# --------------------------------------------------------------------------- writing
def _r(v: float) -> float:
    return round(float(v), DIGITS) + 0.0  # + 0.0: no "-0.0" in the file


def scene_document(spec: SceneSpec, desc: RobotDescription) -> dict[str, Any]:
    """The TOML document of a spec (what :func:`save_scene_file` writes)."""
    top = sm.table_top(desc)
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION, "name": spec.name, "task": spec.task, "seed": spec.seed, "max_steps": spec.max_steps}
    if spec.extra.get("step_limit"):
        doc["step_limit"] = spec.extra["step_limit"]
    doc["rules"] = list(spec.rules)
    if spec.coupled:
        doc["coupled"] = [list(g) for g in spec.coupled]
    source = {k: v for k, v in (spec.extra.get("source") or {}).items() if isinstance(v, (str, int, float, bool))}
    if source:
        doc["source"] = source
    doc["goal"] = dict(spec.goal)
    doc["locations"] = []
    for loc in spec.locations:
        d: dict[str, Any] = {
            "name": loc.name,
            "kind": loc.kind,
            "center": [_r(loc.center[0]), _r(loc.center[1])],
            "size": [_r(v) for v in loc.size],
            "surface": _r(loc.center[2] - top),
        }
        if loc.capacity is not None:
            d["capacity"] = loc.capacity
        if loc.description:
            d["description"] = loc.description
        doc["locations"].append(d)
    doc["objects"] = []
    for o in spec.objects:
        d = {
            "name": o.name,
            "kind": o.kind,
            "shape": o.shape,
            "size": [_r(v) for v in o.size],
            "position": [_r(o.position[0]), _r(o.position[1])],
            "location": o.location,
            "handled_by": list(o.handled_by),
            "mass": _r(o.mass),
            "color": [_r(v) for v in o.rgba],
        }
        if o.yaw:
            d["yaw"] = _r(o.yaw)
        if o.description:
            d["description"] = o.description
        doc["objects"].append(d)
    if spec.fixtures:
        doc["fixtures"] = [
            {"name": f.name, "center": [_r(f.center[0]), _r(f.center[1])], "size": [_r(v) for v in f.size], "color": [_r(v) for v in f.rgba]}
            for f in spec.fixtures
        ]
    if spec.rope is not None:
        rp = spec.rope
        doc["rope"] = {
            "ends": list(rp.ends),
            "segments": rp.segments,
            "radius": _r(rp.radius),
            "mass": _r(rp.mass),
            "stiffness": _r(rp.stiffness),
            "damping": _r(rp.damping),
        }
    return doc


HEADER = """\
# DRMA scene file (format described in docs/scenes.md). World frame, metres and radians:
# x forward from the robot, y to the robot's left, z up; heights relative to the table top.
# Which arm reaches what is not written here: it is computed by inverse kinematics on loading.
"""


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to a scene file")


def _dumps(doc: dict[str, Any]) -> str:
    """TOML with short arrays inline, one rule per line, tables after the scalars
    (``tomli_w`` writes every array one number per line, which makes poses unreadable)."""
    lines = []
    for k, v in doc.items():
        if isinstance(v, dict) or (isinstance(v, list) and v and isinstance(v[0], dict)):
            continue
        if k == "rules" and v:
            lines += [f"{k} = ["] + [f"    {_value(x)}," for x in v] + ["]"]
        else:
            lines.append(f"{k} = {_value(v)}")
    for k, v in doc.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{_value(kk) if not kk.replace('_', '').replace('-', '').isalnum() else kk} = {_value(vv)}" for kk, vv in v.items()]
    for k, v in doc.items():
        if isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {_value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


def scene_text(scene: Scene) -> str:
    """A built scene as scene-file text."""
    if scene.spec is None:
        raise SceneFileError(f"scene {scene.name!r} was not built from a spec and cannot be written as a file", "scene")
    doc = scene_document(scene.spec, scene.description)
    text = HEADER + _dumps(doc)
    assert tomllib.loads(text) == doc, "scene file writer and reader disagree"  # a writer bug, never user input
    return text


def save_scene_file(scene: Scene, path: str | Path) -> Path:
    """Write ``scene`` as a scene file; returns the path."""
    path = Path(path)
    if not path.resolve().parent.exists():
        raise SceneFileError(f"cannot write {path}: directory {path.resolve().parent} does not exist", "file")
    path.write_text(scene_text(scene), encoding="utf-8")
    return path
