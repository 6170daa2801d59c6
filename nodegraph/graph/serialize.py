"""Graph files: networkx node-link JSON, a JSON Schema, and format migrations.

A graph file is ``networkx.node_link_data(G, edges="edges")`` of a MultiDiGraph whose
nodes carry ``type``, ``version`` and ``params`` and whose edges carry ``source_port``
and ``target_port``::

    {"directed": true, "multigraph": true,
     "graph": {"nodegraph": 1, "frames": "1001-1100"},
     "nodes": [{"id": "plate", "type": "ReadImages", "version": 1,
                "params": {"path": "plates/walk.####.exr", ...}}, ...],
     "edges": [{"source": "plate", "target": "retexture", "key": "frames>plate",
                "source_port": "frames", "target_port": "plate"}, ...]}

Loading checks, in order: that the file is JSON, that it fits :data:`GRAPH_SCHEMA`,
that its format number is not newer than the code (older files are migrated by the
ordered list :data:`MIGRATIONS` of pure ``dict -> dict`` functions), and then the
registry's rules (see :meth:`nodegraph.graph.graph.Graph.validate`).  Every error
names the file and the node id / field.
"""

from __future__ import annotations

import json
from typing import Any, Callable

from ..errors import GraphFileError

#: the graph file format this code writes
FORMAT_VERSION = 1


def migrate_0_to_1(data: dict) -> dict:
    """Format 0 (pre-release) kept params at the node's top level; move them."""
    out = dict(data)
    nodes = []
    for n in data.get("nodes", []):
        n = dict(n)
        if "params" not in n:
            n["params"] = {k: v for k, v in n.items() if k not in ("id", "type", "version")}
            for k in list(n["params"]):
                del n[k]
        nodes.append(n)
    out["nodes"] = nodes
    out["graph"] = dict(data.get("graph", {}), nodegraph=1)
    return out


#: MIGRATIONS[n] turns format n into format n + 1
MIGRATIONS: list[Callable[[dict], dict]] = [migrate_0_to_1]
assert len(MIGRATIONS) == FORMAT_VERSION

#: what a node id may hold
ID_PATTERN = r"^[A-Za-z0-9_.:\-]+$"
_ID = {"type": "string", "minLength": 1, "pattern": ID_PATTERN}

GRAPH_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "nodegraph graph file",
    "type": "object",
    "required": ["nodes", "edges"],
    "properties": {
        "directed": {"const": True},
        "multigraph": {"const": True},
        "graph": {
            "type": "object",
            "properties": {
                "nodegraph": {"type": "integer", "minimum": 0},
                "frames": {"type": "string"},
                "name": {"type": "string"},
                "description": {"type": "string"},
            },
        },
        "nodes": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["id", "type"],
                "properties": {
                    "id": _ID,
                    "type": {"type": "string", "minLength": 1},
                    "version": {"type": "integer", "minimum": 0},
                    "params": {"type": "object"},
                },
                "additionalProperties": False,
            },
        },
        "edges": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["source", "target", "source_port", "target_port"],
                "properties": {
                    "source": _ID,
                    "target": _ID,
                    "key": {},
                    "source_port": {"type": "string", "minLength": 1},
                    "target_port": {"type": "string", "minLength": 1},
                },
                "additionalProperties": False,
            },
        },
    },
}


def _where(path_parts, data) -> str:
    """Human form of a JSON path, naming the node id where there is one."""
    parts = list(path_parts)
    if len(parts) >= 2 and parts[0] in ("nodes", "edges") and isinstance(parts[1], int):
        items = data.get(parts[0], [])
        item = items[parts[1]] if parts[1] < len(items) else {}
        if parts[0] == "nodes" and isinstance(item, dict) and "id" in item:
            label = f"node '{item['id']}'"
        elif parts[0] == "edges" and isinstance(item, dict):
            label = f"edge {item.get('source', '?')} -> {item.get('target', '?')}"
        else:
            label = f"{parts[0]}[{parts[1]}]"
        rest = ".".join(str(p) for p in parts[2:])
        return label + (f" field '{rest}'" if rest else "")
    return "/".join(str(p) for p in parts) or "top level"


def check_schema(data: Any, source: str) -> None:
    import jsonschema
    if not isinstance(data, dict):
        raise GraphFileError(f"{source}: a graph file must hold a JSON object, "
                             f"not {type(data).__name__}")
    validator = jsonschema.Draft202012Validator(GRAPH_SCHEMA)
    errors = sorted(validator.iter_errors(data), key=lambda e: list(e.path))
    if errors:
        e = errors[0]
        more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
        raise GraphFileError(f"{source}: {_where(e.path, data)}: {e.message}{more}")


def upgrade(data: dict, source: str) -> dict:
    """Bring a graph dict to :data:`FORMAT_VERSION`, or refuse a newer one by name.

    Runs before the schema check: the schema is this format's, and a newer file
    must be refused as newer, an older one migrated, not either called malformed.
    """
    if not isinstance(data, dict):
        raise GraphFileError(f"{source}: a graph file must hold a JSON object, "
                             f"not {type(data).__name__}")
    if "graph" not in data:
        version = 0
    elif not isinstance(data["graph"], dict):
        raise GraphFileError(f"{source}: field 'graph' must be an object, "
                             f"not {type(data['graph']).__name__}")
    else:
        version = data["graph"].get("nodegraph", FORMAT_VERSION)
    if isinstance(version, bool) or not isinstance(version, int) or version < 0:
        raise GraphFileError(f"{source}: field 'graph.nodegraph' must be the file "
                             f"format number (0 or more), not {version!r}")
    if version > FORMAT_VERSION:
        raise GraphFileError(
            f"{source}: graph file format {version} is newer than this nodegraph "
            f"understands (format {FORMAT_VERSION}); upgrade nodegraph to read it")
    for v in range(version, FORMAT_VERSION):
        try:
            data = MIGRATIONS[v](data)
        except (TypeError, ValueError, KeyError, AttributeError) as e:
            raise GraphFileError(f"{source}: cannot migrate graph file format {v} to "
                                 f"{v + 1}: {type(e).__name__}: {e}") from None
    return data


def read_graph_file(path: str) -> dict:
    """The upgraded, schema-checked dict of a graph file (not yet registry-checked)."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise GraphFileError(f"{path}: no such graph file") from None
    except IsADirectoryError:
        raise GraphFileError(f"{path}: is a folder, not a graph file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise GraphFileError(f"{path}: cannot read graph file: {e}") from None
    return parse_graph_text(text, path)


def parse_graph_text(text: str, source: str) -> dict:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise GraphFileError(f"{source}: not valid JSON: {e.msg} at line {e.lineno} "
                             f"column {e.colno}") from None
    data = upgrade(data, source)
    check_schema(data, source)
    return data


def dumps_graph(data: dict) -> str:
    """Stable text form: sorted keys, two-space indent, trailing newline."""
    return json.dumps(data, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def write_text_atomic(path: str, text: str) -> None:
    """Write a graph file atomically, with the umask's permissions (not 0600)."""
    from .atomic import atomic_write_text
    atomic_write_text(path, text, error=GraphFileError)
