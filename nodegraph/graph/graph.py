"""Graph: a networkx MultiDiGraph of typed nodes, with the Python API of DESIGN.md.

::

    g = Graph()
    scene = g.add("SyntheticScene", scene="metronome", length=100)
    piv = g.add("EstimatePivots", id="pivots", method="motion_field")
    g.connect(scene, "tracks", piv, "tracks")
    pivots = g.evaluate(piv, "pivots")
    g.save("my.json"); g2 = load("my.json")

Nodes carry ``type``, ``version`` and ``params`` (every param, defaults included);
edges carry ``source_port`` and ``target_port``; connections live only in edges.
"""

from __future__ import annotations

import copy
import json
import os
import re
import warnings
from typing import Any, Iterable

import networkx as nx

from ..errors import CycleError, GraphFileError, NodegraphError, ParamError, PortError, ValidationError
from . import serialize
from .node import REGISTRY, Node


#: the entry-point group under which a distribution registers its node families: each
#: entry point names a module whose import registers node types
ENTRY_POINT_GROUP = "nodegraph.nodes"
#: the package's own families, by name: imported through the entry point nodegraph
#: declares, or directly when the installed metadata predates it
BUILTIN_FAMILIES = "nodegraph.nodes"

_PLUGINS_LOADED: set[str] = set()
_ENTRY_POINTS_LOADED: list[bool] = []


def _load_entry_points() -> None:
    """Import every module registered under :data:`ENTRY_POINT_GROUP`, once per process
    (so on every farm worker too, with no variable to set).  A plugin that fails to
    import is reported and skipped: its node types are then unknown, by name."""
    import importlib
    from importlib.metadata import entry_points
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED.append(True)
    modules = []
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.value):
        module = ep.value.partition(":")[0].strip()
        if module not in modules:
            modules.append(module)
    if BUILTIN_FAMILIES not in modules:
        modules.insert(0, BUILTIN_FAMILIES)   # an install made before the entry point
    for module in modules:
        try:
            importlib.import_module(module)
        except Exception as e:   # a third party's bug must not stop every other graph
            if module == BUILTIN_FAMILIES:
                raise
            warnings.warn(f"node plugin {module!r} (entry point group "
                          f"{ENTRY_POINT_GROUP}): cannot import it ({type(e).__name__}: "
                          f"{e}); its node types are unavailable")


def registry() -> dict[str, type[Node]]:
    """Every registered node type by name.

    On first use, imports the node families registered under the entry-point group
    ``nodegraph.nodes`` (the package's own and every installed plugin's), then the
    modules named in the environment variable ``NODEGRAPH_PLUGINS`` (comma-separated;
    for modules that are not installed as a distribution).
    """
    import importlib
    _load_entry_points()
    for mod in filter(None, os.environ.get("NODEGRAPH_PLUGINS", "").split(",")):
        mod = mod.strip()
        if mod and mod not in _PLUGINS_LOADED:
            try:
                importlib.import_module(mod)
            except ImportError as e:
                raise ValidationError(f"NODEGRAPH_PLUGINS: cannot import {mod!r}: {e}") from None
            _PLUGINS_LOADED.add(mod)
    return dict(REGISTRY)


def node_class(type_name: str, where: str = "") -> type[Node]:
    reg = registry()
    cls = reg.get(type_name)
    if cls is None:
        import difflib
        close = difflib.get_close_matches(type_name, reg, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ValidationError(f"{where}unknown node type '{type_name}'{hint}; "
                              "`nodegraph nodes` lists them")
    return cls


class Graph:
    """A graph of nodes.  ``path`` is the file it came from (relative paths in params
    resolve against its folder); ``cache_dir`` the on-disk cache (default
    ``.nodegraph-cache/`` beside the graph file; none for an unsaved graph)."""

    def __init__(self, path: str | None = None, cache_dir: str | None = None,
                 frames: str | None = None, base_dir: str | None = None):
        self.nx = nx.MultiDiGraph()
        self.path = os.path.abspath(path) if path else None
        # where relative paths resolve when there is no file (default: the cwd)
        self._base_dir = os.path.abspath(base_dir) if base_dir else None
        self.cache_dir = cache_dir
        self.attrs: dict[str, Any] = {"nodegraph": serialize.FORMAT_VERSION}
        if frames:
            self.attrs["frames"] = frames
        self._memo: dict[str, dict] = {}
        self.last_stats = None

    # ------------------------------------------------------------------ building
    @property
    def base_dir(self) -> str:
        if self.path:
            return os.path.dirname(self.path)
        return self._base_dir or os.getcwd()

    @property
    def nodes(self) -> list[str]:
        return list(self.nx.nodes)

    def node_type(self, node_id: str) -> type[Node]:
        return node_class(self.nx.nodes[self._known(node_id)]["type"])

    def params(self, node_id: str) -> dict[str, Any]:
        """A copy of the node's explicit params (defaults not filled)."""
        return copy.deepcopy(self.nx.nodes[self._known(node_id)]["params"])

    def resolved_params(self, node_id: str) -> dict[str, Any]:
        """Every param of the node, defaults filled in."""
        cls = self.node_type(node_id)
        out = cls.defaults()
        out.update(self.params(node_id))
        return out

    def _known(self, node_id: str) -> str:
        if node_id not in self.nx:
            import difflib
            close = difflib.get_close_matches(str(node_id), [str(n) for n in self.nx], n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else \
                "; `nodegraph show GRAPH` lists the nodes"
            raise ValidationError(f"no node '{node_id}' in the graph{hint}")
        return node_id

    def _new_id(self, type_name: str) -> str:
        base = "".join(("_" + c.lower()) if c.isupper() else c for c in type_name).lstrip("_")
        i = 1
        while f"{base}{i}" in self.nx:
            i += 1
        return f"{base}{i}"

    def add(self, type_name: str, id: str | None = None, **params) -> str:
        """Add a node of ``type_name`` with ``params``; return its id."""
        cls = node_class(type_name, f"node '{id}': " if id else "")
        node_id = id or self._new_id(type_name)
        if not isinstance(node_id, str) or not re.fullmatch(serialize.ID_PATTERN, node_id):
            raise ValidationError(f"node id {node_id!r}: use letters, digits and _ . : - "
                                  "only (the graph file must be able to hold it)")
        if node_id in self.nx:
            raise ValidationError(f"node '{node_id}' already exists")
        checked = self._check_params(node_id, cls, params)
        self.nx.add_node(node_id, type=cls.type_name, version=cls.version, params=checked)
        return node_id

    def set(self, node_id: str, **params) -> None:
        """Change params of a node."""
        cls = self.node_type(node_id)
        merged = self.params(node_id)
        merged.update(params)
        self.nx.nodes[node_id]["params"] = self._check_params(node_id, cls, merged)

    def _check_params(self, node_id: str, cls: type[Node], params: dict) -> dict:
        where = f"node '{node_id}' ({cls.type_name})"
        out = {}
        for name, value in params.items():
            decl = cls.param(name)
            if decl is None:
                known = ", ".join(p.name for p in cls.params) or "none"
                raise ParamError(f"{where}: unknown param '{name}' (params: {known})")
            out[name] = decl.check(copy.deepcopy(value), where)
        return out

    def connect(self, source: str, source_port: str, target: str, target_port: str) -> None:
        """Connect ``source.source_port`` to ``target.target_port``, checking types."""
        self._check_edge(source, source_port, target, target_port)
        key = f"{source_port}>{target_port}"
        self.nx.add_edge(source, target, key=key, source_port=source_port,
                         target_port=target_port)
        if not nx.is_directed_acyclic_graph(self.nx):
            self.nx.remove_edge(source, target, key=key)
            raise CycleError(f"connecting {source}.{source_port} -> {target}.{target_port} "
                             "would make a cycle")

    def disconnect(self, target: str, target_port: str) -> None:
        for u, v, k, d in list(self.nx.in_edges(target, keys=True, data=True)):
            if d["target_port"] == target_port:
                self.nx.remove_edge(u, v, key=k)

    def _check_edge(self, source, source_port, target, target_port) -> None:
        for n in (source, target):
            if n not in self.nx:
                raise PortError(f"edge {source} -> {target}: no node '{n}' in the graph")
        scls, tcls = self.node_type(source), self.node_type(target)
        out = scls.output(source_port)
        if out is None:
            names = ", ".join(o.name for o in scls.outputs) or "none"
            raise PortError(f"node '{source}' ({scls.type_name}) has no output "
                            f"'{source_port}' (outputs: {names})")
        inp = tcls.input(target_port)
        if inp is None:
            names = ", ".join(i.name for i in tcls.inputs) or "none"
            raise PortError(f"node '{target}' ({tcls.type_name}) has no input "
                            f"'{target_port}' (inputs: {names})")
        if out.type is not inp.type:
            raise PortError(
                f"cannot connect {source}.{source_port} ({out.type_name}) to "
                f"{target}.{target_port} ({inp.type_name}): port types differ")
        for u, _, d in self.nx.in_edges(target, data=True):
            if d["target_port"] == target_port:
                raise PortError(f"input {target}.{target_port} is already connected "
                                f"(from {u}.{d['source_port']})")

    def input_edges(self, node_id: str) -> dict[str, tuple[str, str]]:
        """``{target_port: (source node, source_port)}`` of a node."""
        return {d["target_port"]: (u, d["source_port"])
                for u, _, d in self.nx.in_edges(node_id, data=True)}

    # ---------------------------------------------------------------- validation
    def validate(self) -> list[str]:
        """Check the whole graph against the registry; return warnings, raise errors."""
        notes = []
        frames = self.attrs.get("frames")
        if frames is not None:
            from .framelist import parse_frame_list
            try:
                parse_frame_list(frames)
            except ValueError as e:
                raise GraphFileError(f"graph field 'frames': {e}") from None
        if not nx.is_directed_acyclic_graph(self.nx):
            cycle = nx.find_cycle(self.nx)
            names = " -> ".join([cycle[0][0]] + [e[1] for e in cycle])
            raise CycleError(f"the graph has a cycle: {names}")
        for node_id in self.nx.nodes:
            data = self.nx.nodes[node_id]
            cls = node_class(data["type"], f"node '{node_id}': ")
            where = f"node '{node_id}' ({cls.type_name})"
            self._check_params(node_id, cls, data["params"])
            for p in cls.params:
                if p.required and data["params"].get(p.name) is None:
                    raise ParamError(f"{where}: required param '{p.name}' is not set")
            saved = data.get("version", cls.version)
            if saved != cls.version:
                notes.append(f"{where} was saved with version {saved}; this code has "
                             f"version {cls.version}, so its results may differ")
            connected = set()
            for u, _, d in self.nx.in_edges(node_id, data=True):
                self._check_edge_types(u, d["source_port"], node_id, d["target_port"])
                if d["target_port"] in connected:
                    raise PortError(f"input {node_id}.{d['target_port']} is connected twice")
                connected.add(d["target_port"])
            for inp in cls.inputs:
                if not inp.optional and inp.name not in connected:
                    raise PortError(f"{where}: required input '{inp.name}' "
                                    f"({inp.type_name}) is not connected")
        return notes

    def _check_edge_types(self, source, source_port, target, target_port):
        scls, tcls = self.node_type(source), self.node_type(target)
        out, inp = scls.output(source_port), tcls.input(target_port)
        if out is None:
            raise PortError(f"node '{source}' ({scls.type_name}) has no output '{source_port}'")
        if inp is None:
            raise PortError(f"node '{target}' ({tcls.type_name}) has no input '{target_port}'")
        if out.type is not inp.type:
            raise PortError(
                f"cannot connect {source}.{source_port} ({out.type_name}) to "
                f"{target}.{target_port} ({inp.type_name}): port types differ")

    def check_input_files(self, node_ids: Iterable[str] | None = None) -> None:
        """Refuse, naming node and param, an input file that is not on disk: every path
        param of a node that is not a sink names a file, or a sequence pattern with at
        least one frame (``validate`` and ``run`` check this before any work)."""
        from glob import glob
        from .evaluate import glob_escape
        from .framelist import FRAME_TOKEN
        base = self.base_dir
        for n in sorted(self.nodes if node_ids is None else node_ids):
            cls = self.node_type(n)
            if cls.is_sink():
                continue
            params = self.resolved_params(n)
            for p in cls.params:
                v = params.get(p.name)
                if p.kind != "path" or not p.must_exist or not isinstance(v, str) or not v:
                    continue
                full = os.path.normpath(os.path.join(base, os.path.expanduser(v)))
                if os.path.isfile(full):
                    continue
                where = f"node '{n}' ({cls.type_name}): param '{p.name}' = {v!r}"
                fix = ("fix the path (a relative one is read from the graph file's "
                       f"folder {base}) or --set {n}.{p.name}=PATH")
                if FRAME_TOKEN.search(os.path.basename(full)):
                    pattern = FRAME_TOKEN.sub("*", glob_escape(full))
                    if glob(pattern):
                        continue
                    raise ValidationError(f"{where}: no frame of the sequence is on disk "
                                          f"(looked for {FRAME_TOKEN.sub('*', full)}); {fix}")
                what = "is a folder, not a file" if os.path.isdir(full) else "does not exist"
                raise ValidationError(f"{where}: {full} {what}; {fix}")

    def sinks(self) -> list[str]:
        return [n for n in nx.topological_sort(self.nx) if self.node_type(n).is_sink()]

    def upstream(self, node_id: str) -> set[str]:
        return nx.ancestors(self.nx, self._known(node_id)) | {node_id}

    # --------------------------------------------------------------- evaluation
    def evaluate(self, node_id: str, port: str | None = None, frames: str | None = None,
                 force: bool = False):
        """Compute (lazily, with caching) and return the value of ``node_id.port``.

        With no ``port``, a node with one output returns that output; a sink is run.
        """
        from .evaluate import Evaluator
        self.validate_subgraph(node_id)
        ev = Evaluator(self, cache_dir=self.effective_cache_dir(), force=force,
                       frames=frames, memo=self._memo)
        cls = self.node_type(node_id)
        try:
            if cls.is_sink():
                ev.run_sink(node_id)
                return None
            if port is None:
                if len(cls.outputs) != 1:
                    raise PortError(f"node '{node_id}' has several outputs; name one of "
                                    + ", ".join(o.name for o in cls.outputs))
                port = cls.outputs[0].name
            if cls.output(port) is None:
                raise PortError(f"node '{node_id}' ({cls.type_name}) has no output '{port}'")
            return ev.value(node_id, port)
        finally:
            self.last_stats = ev.stats

    def validate_subgraph(self, node_id: str) -> None:
        sub = Graph(self.path)
        sub.nx = self.nx.subgraph(self.upstream(node_id)).copy()
        for note in sub.validate():
            warnings.warn(note, stacklevel=3)

    def effective_cache_dir(self) -> str | None:
        if self.cache_dir:
            return os.path.abspath(self.cache_dir)
        if self.path:
            return os.path.join(os.path.dirname(self.path), ".nodegraph-cache")
        return None

    def run(self, frames: str | None = None, outputs: Iterable[str] | None = None,
            force: bool = False, jobs: int | None = 1, scheduler: str | None = None,
            progress: bool | None = None, stats: bool = False):
        """Run every sink (or the nodes named in ``outputs``); see :mod:`.evaluate`."""
        from .evaluate import run_graph
        return run_graph(self, frames=frames, outputs=outputs, force=force, jobs=jobs,
                         scheduler=scheduler, progress=progress)

    # ------------------------------------------------------------------- files
    def to_dict(self) -> dict:
        """The node-link dict of DESIGN.md: every param (defaults included), versions."""
        g = nx.MultiDiGraph()
        g.graph.update(self.attrs)
        g.graph["nodegraph"] = serialize.FORMAT_VERSION
        for n in sorted(self.nx.nodes):
            cls = self.node_type(n)
            params = cls.defaults()
            params.update(self.nx.nodes[n]["params"])
            g.add_node(n, type=cls.type_name, version=cls.version, params=params)
        for u, v, k, d in sorted(self.nx.edges(keys=True, data=True),
                                 key=lambda e: (e[1], e[3]["target_port"], e[0])):
            g.add_edge(u, v, key=k, source_port=d["source_port"], target_port=d["target_port"])
        data = nx.node_link_data(g, edges="edges")
        data["nodes"] = sorted(data["nodes"], key=lambda n: n["id"])
        data["edges"] = sorted(data["edges"], key=lambda e: (e["target"], e["target_port"]))
        return data

    def dumps(self) -> str:
        return serialize.dumps_graph(self.to_dict())

    def save(self, path: str | None = None) -> str:
        """Write the graph file (stable key order, diff-friendly); return its path."""
        path = os.path.abspath(path or self.path or "")
        if not path:
            raise GraphFileError("save(): no path given")
        self.path = path
        serialize.write_text_atomic(path, self.dumps())
        return path

    @classmethod
    def from_dict(cls, data: dict, path: str | None = None, source: str | None = None,
                  cache_dir: str | None = None, base_dir: str | None = None) -> "Graph":
        source = source or path or "<graph>"
        data = serialize.upgrade(data, source)
        serialize.check_schema(data, source)
        g = cls(path, cache_dir=cache_dir, base_dir=base_dir)
        g.attrs.update({k: v for k, v in data.get("graph", {}).items()})
        g.attrs["nodegraph"] = serialize.FORMAT_VERSION
        try:
            for n in data["nodes"]:
                if not re.fullmatch(serialize.ID_PATTERN, n["id"]):
                    # the schema's pattern lets a trailing newline through ($ in re)
                    raise ValidationError(f"node {n['id']!r}: a node id holds letters, "
                                          "digits and _ . : - only")
                if n["id"] in g.nx:
                    raise ValidationError(f"node '{n['id']}' appears twice")
                ncls = node_class(n["type"], f"node '{n['id']}': ")
                params = g._check_params(n["id"], ncls, n.get("params", {}))
                g.nx.add_node(n["id"], type=ncls.type_name,
                              version=n.get("version", ncls.version), params=params)
            for e in data["edges"]:
                g._check_edge(e["source"], e["source_port"], e["target"], e["target_port"])
                g.nx.add_edge(e["source"], e["target"],
                              key=f"{e['source_port']}>{e['target_port']}",
                              source_port=e["source_port"], target_port=e["target_port"])
            g.notes = g.validate()
        except NodegraphError as err:
            raise type(err)(f"{source}: {err}") from None
        return g


def load(path: str, cache_dir: str | None = None) -> Graph:
    """Read and check a graph file; relative paths in it resolve against its folder."""
    registry()   # every node family, before the file names its types
    data = serialize.read_graph_file(path)
    g = Graph.from_dict(data, path=os.path.abspath(path), source=path, cache_dir=cache_dir)
    for note in getattr(g, "notes", []):
        warnings.warn(f"{path}: {note}", stacklevel=2)
    g._warned_notes = set(getattr(g, "notes", []))   # run() does not repeat them
    return g


def _override_value(decl, text: str):
    """The value ``--set NODE.PARAM=TEXT`` gives: TEXT read as JSON, except that a
    str, path or frames param takes TEXT as written (``--set n.frames=1001`` is the
    string "1001"), unless TEXT is a quoted JSON string or ``null``."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        return text   # a bare word is a string
    if decl is not None and decl.kind in ("str", "path", "frames") \
            and value is not None and not isinstance(value, str):
        return text
    return value


def apply_overrides(g: Graph, overrides: dict | None, from_text: bool = False) -> None:
    """Apply ``{"node.param": value}`` (``from_text``: values as typed after
    ``--set NODE.PARAM=``) to ``g``.  A node id may itself contain dots."""
    for key, value in (overrides or {}).items():
        node, _, param = key.rpartition(".")
        if not node or not param:
            raise ParamError(f"--set {key}: write NODE.PARAM=VALUE")
        if from_text:
            value = _override_value(g.node_type(node).param(param), value)
        g.set(node, **{param: value})


def run(path: str, frames: str | None = None, outputs: Iterable[str] | None = None,
        force: bool = False, cache_dir: str | None = None, overrides: dict | None = None,
        jobs: int | None = 1, scheduler: str | None = None, progress: bool | None = None,
        overrides_text: dict | None = None):
    """What ``nodegraph run`` does: load, apply ``overrides`` (``{"node.param": value}``;
    ``overrides_text`` likewise with the values as typed on the command line), and run
    the sinks.  Returns the run's statistics."""
    g = load(path, cache_dir=cache_dir)
    apply_overrides(g, overrides)
    apply_overrides(g, overrides_text, from_text=True)
    return g.run(frames=frames, outputs=outputs, force=force, jobs=jobs,
                 scheduler=scheduler, progress=progress)
