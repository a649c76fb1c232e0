"""Pipeline graphs as data: nodes naming stages, wired output -> input, checked before anything runs.

A graph file (YAML or JSON)::

    name: match_meshes
    description: what it does
    inputs:                         # files the user passes with --input NAME=PATH
      source: {description: the source shape}
      truth: {description: optional ground truth, optional: true}
    nodes:
      source_shape:
        stage: load_shape           # a registered stage (fusereg stages)
        inputs: {path: inputs.source}
      source_gfe:
        stage: geodesic_embedding
        inputs: {shape: source_shape, landmarks: source_landmarks.landmarks}
        params: {embedding: {t_coef: 1.0}}

A reference is ``inputs.NAME`` (a graph input), ``NODE.OUTPUT``, or ``NODE`` for a node with one
output. Settings on top of the graph's own ``params`` come from a config file and ``--set``:

    train: {steps: 800}             # a parameter name: applies to every node that has it
    nodes:                          # or per node
      target_flow: {train: {steps: 200}}

``--set NODE.PARAM[.FIELD]=VALUE`` sets one node's value, ``--set PARAM[.FIELD]=VALUE`` every
node's (read by :func:`fusereg.config.apply_overrides`, as the engine's settings are; a caller
with typed values passes mappings of the same keys instead). Node and input names are letters,
digits, ``_`` and ``-``, starting with a letter or ``_`` (a node's name is its folder under
``nodes/``). Unknown stages, nodes, inputs, parameters, bad names, ill-typed values, cycles and
dangling inputs are errors that name the file and the key, raised by :func:`load_graph` before
any work.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from fusereg.config import apply_overrides, build_dataclass, coerce_value, load_config_file
from fusereg.errors import ConfigError
from fusereg.pipeline.registry import StageSpec, get_stage

__all__ = ["Ref", "GraphInput", "Node", "Graph", "load_graph", "parse_graph", "config_layers", "shipped_graph", "shipped_graphs"]

_GRAPH_KEYS = ("name", "description", "inputs", "nodes")
_NODE_KEYS = ("stage", "inputs", "params", "description")
# A node's name is its folder under nodes/ and a word of references and --set: no path
# separators, dots or leading dot (a hidden .tmp-/.old- folder is the runner's).
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")
_NAME_RULE = "letters, digits, '_' and '-', starting with a letter or '_'"


def _graphs_dir() -> Path:
    # Installed, the graphs are the package data fusereg/graphs (pyproject.toml maps pipelines/
    # there); in a checkout (editable install, PYTHONPATH) they are pipelines/ beside the package.
    package = Path(__file__).resolve().parents[1]
    installed = package / "graphs"
    return installed if installed.is_dir() else package.parent / "pipelines"


def shipped_graphs() -> dict[str, Path]:
    """The graphs shipped with fusereg: name -> file (``pipelines/*.yaml``)."""
    return {p.stem: p for p in sorted(_graphs_dir().glob("*.yaml"))}


def shipped_graph(name: str) -> Path:
    """The file of the shipped graph ``name`` (e.g. "scan_to_body"); ConfigError listing the
    shipped graphs when there is none of that name."""
    graphs = shipped_graphs()
    if name not in graphs:
        raise ConfigError(f"{name}: no shipped graph of that name; shipped graphs ({_graphs_dir()}): {', '.join(graphs) or 'none found'}")
    return graphs[name]


@dataclasses.dataclass(frozen=True)
class Ref:
    """Where an input comes from: a graph input (``node`` None) or a node's output."""

    node: str | None
    output: str

    def __str__(self) -> str:
        return f"inputs.{self.output}" if self.node is None else f"{self.node}.{self.output}"


@dataclasses.dataclass(frozen=True)
class GraphInput:
    """A file the user passes to the graph (``--input NAME=PATH``)."""

    name: str
    description: str = ""
    optional: bool = False


@dataclasses.dataclass(frozen=True)
class Node:
    """One stage call: its stage, where each input comes from and its resolved parameters."""

    name: str
    stage: StageSpec
    inputs: dict[str, Ref]
    params: dict[str, object]
    description: str = ""


@dataclasses.dataclass(frozen=True)
class Graph:
    """A validated graph; ``nodes`` are in dependency order (every node after its producers)."""

    name: str
    description: str
    inputs: dict[str, GraphInput]
    nodes: dict[str, Node]
    source: str = "<graph>"

    def depends_on(self, node: str, graph_input: str) -> bool:
        """Whether ``node`` (transitively) reads the graph input ``graph_input``."""
        seen, todo = set(), [node]
        while todo:
            n = todo.pop()
            for ref in self.nodes[n].inputs.values():
                if ref.node is None and ref.output == graph_input:
                    return True
                if ref.node is not None and ref.node not in seen:
                    seen.add(ref.node)
                    todo.append(ref.node)
        return False

    def upstream(self, names) -> list[str]:
        """``names`` and every node they read from, transitively, in dependency order."""
        keep, todo = set(), list(names)
        while todo:
            n = todo.pop()
            if n in keep:
                continue
            if n not in self.nodes:
                raise ConfigError(f"{self.source}: no node {n!r}; nodes: {list(self.nodes)}")
            keep.add(n)
            todo += [r.node for r in self.nodes[n].inputs.values() if r.node is not None]
        return [n for n in self.nodes if n in keep]

    def rewired(self, replace: dict[str, str]) -> Graph:
        """The graph with every input that reads output ``A`` (``"NODE.OUTPUT"``) reading ``B``
        instead, for each ``A: B`` of ``replace``: another producer of the same kind of value
        (a registration's fit fed by a landmark-free start instead of FUSE's map); an ``A`` of
        the form ``"NODE:PORT"`` feeds that one input (connected or optional and free) from ``B``.
        The nodes nothing reads any more stay; take :meth:`subgraph` of what is wanted."""
        refs, ports = {}, {}
        for old, new in replace.items():
            b = _parse_ref(new, f"{self.source}: rewiring {old!r}")
            if b.node is not None and (b.node not in self.nodes or self.nodes[b.node].stage.output(b.output) is None):
                raise ConfigError(f"{self.source}: rewiring: {new!r} is not a node output")
            node, colon, port = old.partition(":")
            if colon:  # NODE:PORT, an input of one node (connected or not) fed by B
                if node not in self.nodes or self.nodes[node].stage.input(port) is None:
                    raise ConfigError(f"{self.source}: rewiring: {old!r} is not a node's input")
                ports[(node, port)] = b
                continue
            a = _parse_ref(old, f"{self.source}: rewiring {old!r}")
            if a.node is not None and (a.node not in self.nodes or self.nodes[a.node].stage.output(a.output) is None):
                raise ConfigError(f"{self.source}: rewiring: {old!r} is not a node output")
            refs[a] = b
        wiring = {n: {p: refs.get(r, r) for p, r in node.inputs.items()} for n, node in self.nodes.items()}
        for (n, port), b in ports.items():
            wiring[n][port] = b
        order = _topological(wiring, self.source)
        nodes = {n: dataclasses.replace(self.nodes[n], inputs=wiring[n]) for n in order}
        for n, node in nodes.items():
            for port, r in node.inputs.items():
                if r.node is None:
                    continue
                given, taken = self.nodes[r.node].stage.output(r.output), node.stage.input(port)
                if not any(issubclass(c, taken.classes) for c in given.classes):
                    raise ConfigError(f"{self.source}: rewiring gives {n}.{port} {given.type_name}, but it takes {taken.type_name}")
        return dataclasses.replace(self, nodes=nodes)

    def subgraph(self, names) -> Graph:
        """The graph restricted to ``names`` (which must include every producer they read from)
        and to the graph inputs those nodes read."""
        keep = set(names)
        unknown = sorted(keep - set(self.nodes))
        if unknown:
            raise ConfigError(f"{self.source}: no node(s) {unknown}; nodes: {list(self.nodes)}")
        for n in keep:
            missing = [str(r) for r in self.nodes[n].inputs.values() if r.node is not None and r.node not in keep]
            if missing:
                raise ConfigError(f"{self.source}: subgraph leaves {n!r} without its inputs {missing}")
        nodes = {n: node for n, node in self.nodes.items() if n in keep}
        used = {r.output for node in nodes.values() for r in node.inputs.values() if r.node is None}
        return dataclasses.replace(self, nodes=nodes, inputs={k: v for k, v in self.inputs.items() if k in used})


def _mapping(value, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
    return value


def _check_keys(d: dict, allowed, where: str) -> None:
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {list(allowed)}")


def _check_name(name, what: str, where: str) -> None:
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ConfigError(f"{where}: {what} name {name!r} is not allowed; use {_NAME_RULE}")


def _parse_ref(text, where: str) -> Ref:
    if not isinstance(text, str) or not text:
        raise ConfigError(f"{where}: expected a reference 'inputs.NAME', 'NODE' or 'NODE.OUTPUT', got {text!r}")
    head, _, tail = text.partition(".")
    if head == "inputs":
        if not tail:
            raise ConfigError(f"{where}: 'inputs.' needs an input name")
        return Ref(None, tail)
    return Ref(head, tail)  # tail "" = the node's only output, resolved once the node is known


def _is_config(typ) -> bool:
    return dataclasses.is_dataclass(typ) and isinstance(typ, type)


def _check_value(stage: StageSpec, param: str, value, where: str):
    """Type-check one raw value for ``param``; dataclass params take (partial) mappings."""
    spec = stage.param(param)
    if spec is None:
        allowed = [p.name for p in stage.params]
        raise ConfigError(f"{where}: stage {stage.name!r} has no parameter {param!r}; allowed: {allowed}")
    if _is_config(spec.type):
        build_dataclass(spec.type, value, where)
        return value
    return coerce_value(value, spec.type, where)


def _own_section(stage: StageSpec, node: str, param: str, value) -> tuple[str, object]:
    """``(NODE, {FIELD: value})`` for a field of the node's settings section named like the node
    itself, given where a parameter goes: match_volumes' node ``verdict`` takes
    ``verdict.max_flipped`` as ``verdict.verdict.max_flipped`` (both work)."""
    own = stage.param(node)
    if stage.param(param) is None and own is not None and _is_config(own.type) and param in {f.name for f in dataclasses.fields(own.type)}:
        return node, {param: value}
    return param, value


def _resolve_params(stage: StageSpec, layers: list[tuple[str, dict]], node: str) -> dict:
    """Defaults, then each (origin, {param: value}) layer in turn; configs merge field by field."""
    merged: dict[str, object] = {}
    for origin, values in layers:
        for param, value in values.items():
            param, value = _own_section(stage, node, param, value)
            spec = stage.param(param)
            if spec is not None and _is_config(spec.type) and isinstance(value, (dict, type(None))):
                # An empty section (``train:``) sets nothing. Fields are checked on top of what
                # earlier layers set: a combination is valid only as a whole (a shorter
                # embedding.landmarks needs orientation_weight 0, which another layer may set).
                value = {**merged.get(param, {}), **(value or {})}
            merged[param] = _check_value(stage, param, value, f"{origin}: {node}.{param}")
    out = {}
    for p in stage.params:
        if p.name in merged and _is_config(p.type):
            checked = build_dataclass(p.type, merged[p.name], f"{node}.{p.name}")
            # On top of the stage's default (which may differ from the class's own defaults).
            out[p.name] = dataclasses.replace(p.default, **{k: getattr(checked, k) for k in merged[p.name]})
        else:
            out[p.name] = merged.get(p.name, p.default)
    return out


def config_layers(config: dict, origin: str, node_names, params_by_node: dict[str, set[str]]) -> dict[str, dict]:
    """Split a settings mapping (see module doc) into {node: {param: value}}."""
    out: dict[str, dict] = {n: {} for n in node_names}
    all_params = sorted(set().union(*params_by_node.values())) if params_by_node else []
    per_node: dict[str, dict] = {}
    for key, value in config.items():
        if key == "nodes":
            for node, values in _mapping(value, f"{origin}: nodes").items():
                if node not in out:
                    raise ConfigError(f"{origin}: nodes.{node}: no such node; nodes: {list(node_names)}")
                per_node[node] = _mapping(values, f"{origin}: nodes.{node}")
            continue
        takers = [n for n in node_names if key in params_by_node[n]]
        if not takers:
            raise ConfigError(f"{origin}: {key!r} is neither 'nodes' nor a parameter of this graph's stages; parameters: {all_params}")
        for n in takers:
            out[n][key] = value
    # Per-node values win over broadcast ones whatever the key order; sections merge field by field.
    for node, values in per_node.items():
        for param, value in values.items():
            old = out[node].get(param)
            out[node][param] = {**old, **value} if isinstance(old, dict) and isinstance(value, dict) else value
    return out


def parse_graph(data: dict, source: str = "<graph>", config: dict | None = None, config_origin: str = "config", overrides=()) -> Graph:
    """Validate graph data (see module doc) with optional settings; raises ConfigError.

    ``overrides`` are ``--set`` items in order, each a ``KEY=VALUE`` string or a mapping of typed
    values in the same form (``{"NODE": {"PARAM": v}}``, ``{"PARAM": v}``): see
    :func:`fusereg.config.apply_overrides`.
    """
    data = _mapping(data, source)
    _check_keys(data, _GRAPH_KEYS, source)
    name = data.get("name") or Path(source).stem
    inputs = {}
    for key, decl in _mapping(data.get("inputs"), f"{source}: inputs").items():
        _check_name(key, "input", f"{source}: inputs")
        decl = _mapping(decl, f"{source}: inputs.{key}")
        _check_keys(decl, ("description", "optional"), f"{source}: inputs.{key}")
        inputs[key] = GraphInput(key, str(decl.get("description", "")), bool(decl.get("optional", False)))
    raw_nodes = _mapping(data.get("nodes"), f"{source}: nodes")
    if not raw_nodes:
        raise ConfigError(f"{source}: the graph has no nodes")
    if "inputs" in raw_nodes:
        raise ConfigError(f"{source}: nodes.inputs: 'inputs' is reserved for graph inputs; rename the node")
    for node in raw_nodes:
        _check_name(node, "node", f"{source}: nodes")

    stages, wiring, graph_params = {}, {}, {}
    for node, spec in raw_nodes.items():
        where = f"{source}: nodes.{node}"
        spec = _mapping(spec, where)
        _check_keys(spec, _NODE_KEYS, where)
        if "stage" not in spec:
            raise ConfigError(f"{where}: missing 'stage'")
        try:
            stages[node] = get_stage(spec["stage"])
        except ConfigError as exc:
            raise ConfigError(f"{where}.stage: {exc}") from None
        wiring[node] = {k: _parse_ref(v, f"{where}.inputs.{k}") for k, v in _mapping(spec.get("inputs"), f"{where}.inputs").items()}
        graph_params[node] = _mapping(spec.get("params"), f"{where}.params")

    # Wiring: every input known, every required input fed, every reference to something real.
    for node, refs in wiring.items():
        stage, where = stages[node], f"{source}: nodes.{node}.inputs"
        for port_name, ref in list(refs.items()):
            port = stage.input(port_name)
            if port is None:
                raise ConfigError(f"{where}.{port_name}: stage {stage.name!r} has no input {port_name!r}; inputs: {[p.name for p in stage.inputs]}")
            if ref.node is None:
                decl = inputs.get(ref.output)
                if decl is None:
                    raise ConfigError(f"{where}.{port_name}: {ref} is not a declared graph input; inputs: {sorted(inputs)}")
                if Path not in port.classes:
                    raise ConfigError(f"{where}.{port_name}: graph inputs are files, but {stage.name}.{port_name} takes {port.type_name}")
                if decl.optional and not port.optional:
                    raise ConfigError(f"{where}.{port_name}: optional graph input {ref} feeds a required input")
                continue
            if ref.node not in stages:
                raise ConfigError(f"{where}.{port_name}: {ref.node!r} is not a node; nodes: {list(raw_nodes)}")
            producer = stages[ref.node]
            if not ref.output:
                if len(producer.outputs) != 1:
                    raise ConfigError(f"{where}.{port_name}: {ref.node!r} has outputs {[o.name for o in producer.outputs]}; name one")
                ref = refs[port_name] = Ref(ref.node, producer.outputs[0].name)
            out = producer.output(ref.output)
            if out is None:
                raise ConfigError(f"{where}.{port_name}: {ref.node!r} has no output {ref.output!r}; outputs: {[o.name for o in producer.outputs]}")
            # Overlapping types pass here (a mesh-or-cloud into a mesh-only stage); the value's
            # actual type is checked when the node runs.
            if not any(issubclass(c, port.classes) for c in out.classes):
                raise ConfigError(f"{where}.{port_name}: {ref} gives {out.type_name}, but {stage.name}.{port_name} takes {port.type_name}")
        missing = [p.name for p in stage.inputs if not p.optional and p.name not in refs]
        if missing:
            raise ConfigError(f"{where}: required input(s) {missing} of stage {stage.name!r} are not connected")

    order = _topological(wiring, source)

    node_names = list(raw_nodes)
    params_by_node = {n: {p.name for p in stages[n].params} for n in node_names}
    layers = {n: [(source, graph_params[n])] for n in node_names}
    extra = []
    if config:
        extra.append((config_origin, config))
    if overrides:
        extra.append(("--set", apply_overrides({}, overrides, nodes=node_names)))
    for origin, settings in extra:
        for n, values in config_layers(settings, origin, node_names, params_by_node).items():
            layers[n].append((origin, values))
    nodes = {}
    for n in order:
        spec = raw_nodes[n]
        params = _resolve_params(stages[n], layers[n], n)
        nodes[n] = Node(n, stages[n], wiring[n], params, str(spec.get("description", "")))
    return Graph(str(name), str(data.get("description", "")), inputs, nodes, source)


def _topological(wiring: dict[str, dict[str, Ref]], source: str) -> list[str]:
    deps = {n: {r.node for r in refs.values() if r.node is not None} for n, refs in wiring.items()}
    order, done = [], set()
    while len(order) < len(deps):
        ready = [n for n in deps if n not in done and deps[n] <= done]
        if not ready:
            cycle = sorted(n for n in deps if n not in done)
            raise ConfigError(f"{source}: the graph has a cycle among nodes {cycle}")
        for n in ready:  # file order among ready nodes keeps runs readable and stable
            order.append(n)
            done.add(n)
    return order


def load_graph(path: str | Path, config: str | Path | dict | None = None, overrides=()) -> Graph:
    """Read and validate a graph file, with an optional settings file (or mapping) and ``--set``
    items (strings or typed mappings, as for :func:`parse_graph`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such graph file")
    data = load_config_file(path)
    origin = "config"
    if isinstance(config, (str, Path)):
        origin, config = str(config), load_config_file(config)
    return parse_graph(data, str(path), config, origin, overrides)
