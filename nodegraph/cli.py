"""The ``nodegraph`` command: run, validate, nodes, show.

User errors print one line on stderr and exit with status 2; a traceback means a bug.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
import warnings

from .errors import NodegraphError


def _parse_set(items: list[str]) -> dict:
    """``{"node.param": text}`` of the ``--set`` options; the graph reads the text."""
    out = {}
    for item in items or []:
        key, eq, text = item.partition("=")
        if not eq or "." not in key:
            raise NodegraphError(f"--set {item!r}: write NODE.PARAM=VALUE")
        out[key] = text
    return out


def cmd_run(args) -> int:
    from .graph.graph import run
    stats = run(args.graph, frames=args.frames, outputs=args.output or None,
                force=args.force, cache_dir=args.cache,
                overrides_text=_parse_set(args.set),
                jobs=args.jobs, scheduler=args.scheduler,
                progress=not args.quiet)
    if args.stats:
        print(stats.table(), file=sys.stderr)
    if not args.quiet:
        print(f"nodegraph: {stats.frames_summary()} in {stats.seconds:.1f} s", file=sys.stderr)
    return 0


def cmd_validate(args) -> int:
    from .graph.graph import load
    g = load(args.graph)
    g.check_input_files()
    print(f"{args.graph}: valid ({len(g.nodes)} nodes, {g.nx.number_of_edges()} edges, "
          f"sinks: {', '.join(g.sinks()) or 'none'})")
    return 0


def catalogue(type_name: str | None = None, markdown: bool = False,
              package_only: bool = False) -> str:
    """The node catalogue from the declarations; ``package_only`` leaves out node types
    registered from outside nodegraph (plugins, tests), as the README's does."""
    from .graph.graph import node_class, registry
    reg = registry()
    if package_only:
        reg = {k: v for k, v in reg.items() if v.__module__.startswith("nodegraph.")}
    names = [type_name] if type_name else sorted(reg)
    lines = []
    for name in names:
        cls = node_class(name)
        ins = ", ".join(f"{i.name}{'?' if i.optional else ''}: {i.type_name}" for i in cls.inputs)
        outs = ", ".join(f"{o.name}: {o.type_name}" for o in cls.outputs)
        if markdown:
            lines.append(f"### `{cls.type_name}`  ({ins or '-'} -> {outs or 'sink'})")
            lines.append("")
            lines.append(cls.summary())
            lines.append("")
            for p in cls.params:
                lines.append(f"- `{p.name}` ({p.describe()}): {p.doc}")
            lines.append("")
            continue
        lines.append(f"{cls.type_name} (version {cls.version}): {ins or '-'} -> {outs or 'sink'}")
        lines.append(f"    {cls.summary()}")
        if type_name:
            for i in cls.inputs:
                lines.append(f"    input  {i.name}: {i.type_name}"
                             f"{' (optional)' if i.optional else ''}  {i.doc}")
            for o in cls.outputs:
                lines.append(f"    output {o.name}: {o.type_name}  {o.doc}")
        for p in cls.params:
            lines.append(f"    param  {p.name} ({p.describe()}): {p.doc}")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def cmd_nodes(args) -> int:
    sys.stdout.write(catalogue(args.type, markdown=args.markdown))
    return 0


def cmd_show(args) -> int:
    from .graph.graph import load
    g = load(args.graph)
    if args.dot:
        print("digraph nodegraph {")
        print("  rankdir=LR; node [shape=box, fontname=Helvetica];")
        for n in sorted(g.nodes):
            print(f'  "{n}" [label="{n}\\n{g.node_type(n).type_name}"];')
        for u, v, d in g.nx.edges(data=True):
            print(f'  "{u}" -> "{v}" [label="{d["source_port"]} > {d["target_port"]}"];')
        print("}")
        return 0
    from .graph.evaluate import graph_topological
    for n in graph_topological(g):
        cls = g.node_type(n)
        print(f"{n} ({cls.type_name})")
        for port, (src, sport) in sorted(g.input_edges(n).items()):
            print(f"    {port} <- {src}.{sport}")
        explicit = g.params(n)
        for k in sorted(explicit):
            print(f"    {k} = {json.dumps(explicit[k])}")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line on stderr (exit status 2) too."""

    def error(self, message):
        self.exit(2, f"nodegraph: error: {' '.join(message.split())} "
                     f"(see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nodegraph", description=(
        "Cartoon timing for live-action footage: run node graphs headless."))
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a graph file's sinks")
    r.add_argument("graph", help="graph file (JSON)")
    r.add_argument("--frames", help="frames to write, e.g. 1001-1100, 1001,1010-1020, 1-100x5")
    r.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE",
                   help="override a param (VALUE as JSON; text params take it as "
                        "written); repeatable")
    r.add_argument("--cache", metavar="DIR",
                   help="cache folder (default .nodegraph-cache/ beside the graph file)")
    r.add_argument("--force", action="store_true",
                   help="recompute everything and re-write outputs that are up to date")
    r.add_argument("--output", action="append", metavar="NODE",
                   help="run only this node (and what it needs); repeatable")
    r.add_argument("--jobs", type=int, default=0, metavar="N",
                   help="local worker processes for frames (default 0: one per core)")
    r.add_argument("--scheduler", metavar="ADDRESS",
                   help="Dask scheduler for frames: tcp://HOST:PORT, or local:N")
    r.add_argument("--stats", action="store_true", help="print time spent per node")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.add_argument("--verbose", "-v", action="store_true",
                   help="also print the nodes' decisions (e.g. why a pair is not a joint) "
                        "and what the native libraries (FFmpeg, OpenImageIO, OpenEXR) "
                        "said about the files read")
    r.set_defaults(func=cmd_run)

    v = sub.add_parser("validate", help="check a graph file without running it")
    v.add_argument("graph")
    v.set_defaults(func=cmd_validate)

    n = sub.add_parser("nodes", help="the node catalogue")
    n.add_argument("type", nargs="?", help="one node type, in full")
    n.add_argument("--markdown", action="store_true", help="Markdown, for the README")
    n.set_defaults(func=cmd_nodes)

    s = sub.add_parser("show", help="print a graph as text, or as Graphviz DOT")
    s.add_argument("graph")
    s.add_argument("--dot", action="store_true", help="Graphviz DOT")
    s.set_defaults(func=cmd_show)
    return p


@contextlib.contextmanager
def _verbose():
    """The nodes' INFO lines and the native libraries' words (``nodegraph.native``,
    kept out of the terminal by :mod:`nodegraph.io.native_log`) on stderr, for
    ``--verbose``; warnings keep their one path (showwarning), errors theirs."""
    lg, native = logging.getLogger("nodegraph"), logging.getLogger("nodegraph.native")
    info = logging.StreamHandler(sys.stderr)
    info.setFormatter(logging.Formatter("nodegraph: %(message)s"))
    info.addFilter(lambda r: r.levelno < logging.WARNING)
    only_errors = logging.Filter()
    only_errors.filter = lambda r: r.levelno >= logging.ERROR
    roots = list(logging.getLogger().handlers)
    levels = lg.level, native.level
    for h in roots:
        h.addFilter(only_errors)
    lg.addHandler(info)
    lg.setLevel(logging.INFO)
    native.setLevel(logging.DEBUG)
    try:
        yield
    finally:
        lg.removeHandler(info)
        lg.setLevel(levels[0])
        native.setLevel(levels[1])
        for h in roots:
            h.removeFilter(only_errors)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format="nodegraph: %(message)s")
    # Dask's own chatter (cluster start-up, connections) is not the user's business;
    # its warnings (a worker died and was restarted) are.  Read by dask.config when
    # distributed is first imported, here and in the workers it starts.
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")

    def show_warning(message, category, filename, lineno, file=None, line=None):
        print(f"nodegraph: warning: {message}", file=sys.stderr)

    warnings.showwarning = show_warning
    try:
        with _verbose() if getattr(args, "verbose", False) else contextlib.nullcontext():
            return args.func(args)
    except NodegraphError as e:
        msg = " ".join(str(e).split())
        print(f"nodegraph: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nodegraph: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `nodegraph nodes | head`
        os._exit(0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
