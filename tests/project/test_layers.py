"""The import graph of `cli`, `mmcd_model` and `mmcd_data` (docs/architecture.md §2): layers are
one-way, modules form no cycle, and no module reaches into another's private names.

The graph is read from the source with `ast`, so imports inside functions count as much as those
at the top of a module: a lazy import hides no edge from this test.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from support import REPO

ROOT = REPO
PACKAGES = ("cli", "mmcd_model", "mmcd_data")  # highest layer first

# Finer contracts inside a package: each entry lists layers, highest first; a module may import
# modules of its own layer's group only if `independent` is False, and never a module of a
# layer above it.
CONTRACTS = {
    # The rooms of mmcd_model (docs/architecture.md §3.2): nets ← data ← training / evaluation,
    # with families above both. `name.*` is every module of a subpackage; a module named on its
    # own is placed by that entry, not by its folder's. Three are placed apart, on purpose:
    # - `evaluation.reproduce` drives the whole grid (fit, eval, stress, the families) and writes
    #   the paper's tables beside the other reports, so it lives in evaluation/ but sits on top;
    # - `evaluation.metrics` and `training.distributed` serve both rooms (the validation score in
    #   fit is eval's own score; fit and eval run under the same torchrun ranks), so they sit
    #   below training and evaluation, and may import neither;
    # - `families.stg` is the STG baseline's network and graphs, without a procedure (fit and
    #   eval are `families.stg_run`'s): the closed loop (`evaluation.online`) drives with it as
    #   it drives with `nets`, so it sits below evaluation too, with its input, the object graphs
    #   (`families.object_graph`).
    "mmcd_model rooms": {
        "layers": [
            ["mmcd_model.evaluation.reproduce"],
            ["mmcd_model.families.*"],
            ["mmcd_model.training.*", "mmcd_model.evaluation.*"],
            [
                "mmcd_model.training.distributed|mmcd_model.evaluation.metrics"
                "|mmcd_model.families.stg|mmcd_model.families.object_graph"
            ],
            ["mmcd_model.data.*"],
            ["mmcd_model.nets.*"],
        ],
        "independent": True,
    },
    # The commands: reproduce drives fit and eval; fit and eval share helpers only through
    # lower modules (nets, data), so evaluating never needs the trainer.
    "mmcd_model commands": {
        "layers": [
            ["mmcd_model.evaluation.reproduce"],
            ["mmcd_model.training.train", "mmcd_model.evaluation.evaluate"],
        ],
        "independent": True,
    },
    # The model families (docs/model.md §10): reproduce and the CLI dispatch through families;
    # a family's own procedure (aml, stg_run over stg) builds on fit and eval, which never know of
    # families.
    "model families": {
        "layers": [
            ["mmcd_model.evaluation.reproduce"],
            ["mmcd_model.families.dispatch"],
            ["mmcd_model.families.aml", "mmcd_model.families.stg_run|mmcd_model.families.stg"],
            ["mmcd_model.training.train", "mmcd_model.evaluation.evaluate"],
        ],
        "independent": True,
    },
    # The rooms of mmcd_data (docs/architecture.md §3.1): the commands on a dataset (inspect, the
    # split) over the probe, which split runs when it builds case C and which reads case folders;
    # the case folders, ingest and the generator over the source adapters, over our MCAP profile,
    # over the checks and synchronisation of a recording, over the dataset's members, over file
    # plumbing, the figures' helpers and geometry. `schema`, `errors` and `trial` stand at the top
    # of the package and below every room.
    "mmcd_data rooms": {
        "layers": [
            ["mmcd_data.inspect.*", "mmcd_data.split.trials"],
            ["mmcd_data.probe.*"],
            ["mmcd_data.split.*", "mmcd_data.ingest.*", "mmcd_data.sim.*"],
            ["mmcd_data.sources.*"],
            ["mmcd_data.mcap.*"],
            ["mmcd_data.recording.*"],
            ["mmcd_data.dataset.*"],
            ["mmcd_data.io.*", "mmcd_data.report.*", "mmcd_data.geometry.*"],
        ],
        "independent": True,
    },
    # The MCAP package (mmcd_data/mcap/): trial <-> MCAP on top; writer, record scan, check and
    # in-memory read-back in the middle; the profile's schemas, encoders and decoders at the bottom.
    "mcap package": {
        "layers": [
            ["mmcd_data.mcap.trial_io"],
            [
                "mmcd_data.mcap.writer",
                "mmcd_data.mcap.reader",
                "mmcd_data.mcap.check",
                "mmcd_data.mcap.readback",
            ],
            ["mmcd_data.mcap.profile"],
        ],
        "independent": False,
    },
    # Each source adapter stands alone; what two need lives below both (trial, quaternion, schema).
    "source adapters": {
        "layers": [
            [
                "mmcd_data.sources.coopernaut",
                "mmcd_data.sources.ros2|mmcd_data.sources.ros2_bag|mmcd_data.sources.ros2_decode"
                "|mmcd_data.sources.topic_map|mmcd_data.sources.ros_msgdefs",
            ]
        ],
        "independent": True,
    },
}


def module_files() -> dict[str, Path]:
    """Dotted module name → source file, for every module of the three packages."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _owner(name: str, modules: dict[str, Path]) -> str | None:
    """The project module a dotted name lives in (`mmcd_data.schema.EGO` → `mmcd_data.schema`)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def imports_of(module: str, modules: dict[str, Path]) -> set[str]:
    """The project modules `module` imports, wherever the import statement stands, plus
    `module._name` for a private name of another project module it imports or uses."""
    path = modules[module]
    tree = ast.parse(path.read_text(), filename=str(path))
    edges: set[str] = set()
    aliases: dict[str, str] = {}  # local name bound to a project module → that module
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if (target := _owner(a.name, modules)) is not None:
                    edges.add(target)
                    if a.asname and a.name in modules:
                        aliases[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(node, module, path.name == "__init__.py")
            for a in node.names:
                full = f"{source}.{a.name}"
                if full in modules:  # `from pkg import submodule`
                    edges.add(full)
                    aliases[a.asname or a.name] = full
                elif (target := _owner(source, modules)) is not None:
                    edges.add(target)
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        edges.add(f"{target}.{a.name}")
    for node in ast.walk(tree):  # `module._private(...)` through an alias bound above
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
        ):
            edges.add(f"{aliases[node.value.id]}.{node.attr}")
    edges.discard(module)
    return edges


def import_graph() -> dict[str, set[str]]:
    modules = module_files()
    return {m: imports_of(m, modules) for m in modules}


def _rank(module: str) -> int:
    return len(PACKAGES) - PACKAGES.index(module.split(".")[0])


def layer_violations(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    """Edges from a lower package to a higher one (`mmcd_data` → `mmcd_model`, …)."""
    return {(a, b) for a, targets in graph.items() for b in targets if _rank(a) < _rank(b)}


def private_uses(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    """Uses of another module's `_private` name."""
    return {
        (a, b)
        for a, targets in graph.items()
        for b in targets
        if b.rpartition(".")[2].startswith("_")
    }


def _in_subpackage(module: str, pattern: str) -> bool:
    """`pattern` is `pkg.*`: the package `pkg` itself or any module under it."""
    package = pattern.removesuffix(".*")
    return module == package or module.startswith(package + ".")


def _group_of(module: str, layers: list[list[str]]) -> tuple[int, int] | None:
    """(layer, group) of a module: where it is named, else where its subpackage (`pkg.*`) is."""
    members = [
        (i, j, m)
        for i, layer in enumerate(layers)
        for j, group in enumerate(layer)
        for m in group.split("|")
    ]
    for i, j, member in members:
        if member == module:
            return i, j
    for i, j, member in members:
        if member.endswith(".*") and _in_subpackage(module, member):
            return i, j
    return None


def contract_violations(graph: dict[str, set[str]]) -> set[tuple[str, str]]:
    """Edges that climb a layer of a contract, or join two independent groups of one layer."""
    bad = set()
    for contract in CONTRACTS.values():
        layers = contract["layers"]
        for a, targets in graph.items():
            if (pa := _group_of(a, layers)) is None:
                continue
            for b in targets:
                if (pb := _group_of(b, layers)) is None:
                    continue
                climbs = pb[0] < pa[0]
                crosses = pb[0] == pa[0] and pb[1] != pa[1] and contract["independent"]
                if climbs or crosses:
                    bad.add((a, b))
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next((c for c in children if c in graph), None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph()


def test_the_graph_covers_all_three_packages(graph):
    assert {m.split(".")[0] for m in graph} == set(PACKAGES)
    assert "mmcd_data.schema" in graph["mmcd_data.recording.sync"]  # a module-level import
    assert "mmcd_model.training.train" in graph["cli.model_commands"]  # an import inside a function


def test_no_lower_layer_imports_a_higher_one(graph):
    assert layer_violations(graph) == set()


def test_no_private_name_of_another_module_is_used(graph):
    assert private_uses(graph) == set()


def test_package_contracts_hold(graph):
    assert contract_violations(graph) == set()


def test_no_import_cycle(graph):
    assert cycles(graph) == []


def test_the_checks_catch_what_they_forbid():
    """Each rule on a small graph that breaks it (the checks are not vacuous)."""
    bad = {
        "mmcd_data.a": {"mmcd_model.b", "mmcd_data.c._hidden"},
        "mmcd_model.b": {"mmcd_data.a"},
        "mmcd_data.c": set(),
        "mmcd_data.mcap.profile": {"mmcd_data.mcap.trial_io"},
        "mmcd_data.mcap.trial_io": set(),
        "mmcd_model.evaluation.evaluate": {
            "mmcd_model.training.train",
            "mmcd_model.training.distributed",
        },
        "mmcd_model.training.train": {"mmcd_model.families.dispatch"},
        "mmcd_model.families.dispatch": set(),
        "mmcd_model.families.aml": {"mmcd_model.families.stg_run"},
        "mmcd_model.families.stg_run": set(),
        # the rooms: a net that reads the loader, data that needs the trainer, metrics above eval
        "mmcd_model.nets": {"mmcd_model.data.loader"},
        "mmcd_model.data.loader": {"mmcd_model.training.trainer"},
        "mmcd_model.evaluation.metrics": {"mmcd_model.evaluation.stress"},
        "mmcd_model.training.trainer": {"mmcd_model.evaluation.metrics"},
        "mmcd_model.evaluation.stress": set(),
        "mmcd_model.training.distributed": set(),
        "mmcd_model.evaluation.reproduce": {
            "mmcd_model.training.train",
            "mmcd_model.families.dispatch",
        },
        # the rooms of mmcd_data: file plumbing that reads a dataset member, two generator-level
        # rooms that know each other, the split command above the probe (allowed)
        "mmcd_data.io.atomic": {"mmcd_data.dataset.card"},
        "mmcd_data.dataset.card": set(),
        "mmcd_data.sim.generate": {"mmcd_data.ingest.dataset"},
        "mmcd_data.ingest.dataset": set(),
        "mmcd_data.split.trials": {"mmcd_data.probe.learnability"},
        "mmcd_data.probe.learnability": set(),
    }
    assert layer_violations(bad) == {("mmcd_data.a", "mmcd_model.b")}
    assert private_uses(bad) == {("mmcd_data.a", "mmcd_data.c._hidden")}
    assert contract_violations(bad) == {
        ("mmcd_data.mcap.profile", "mmcd_data.mcap.trial_io"),
        ("mmcd_model.evaluation.evaluate", "mmcd_model.training.train"),
        ("mmcd_model.training.train", "mmcd_model.families.dispatch"),
        ("mmcd_model.families.aml", "mmcd_model.families.stg_run"),
        ("mmcd_model.nets", "mmcd_model.data.loader"),
        ("mmcd_model.data.loader", "mmcd_model.training.trainer"),
        ("mmcd_model.evaluation.metrics", "mmcd_model.evaluation.stress"),
        ("mmcd_data.io.atomic", "mmcd_data.dataset.card"),
        ("mmcd_data.sim.generate", "mmcd_data.ingest.dataset"),
    }
    assert cycles(bad) == [["mmcd_data.a", "mmcd_model.b"]]


def test_mmcd_data_keeps_only_the_contract_at_its_top():
    """Every module of mmcd_data lives in a room (docs/architecture.md §3.1) but the contract's
    names (`schema`), its errors and its in-memory shapes (`trial`)."""
    top = {p.stem for p in (ROOT / "mmcd_data").glob("*.py")}
    assert top == {"__init__", "schema", "errors", "trial"}


def test_lazy_and_relative_imports_are_read(tmp_path):
    pkg = tmp_path / "mmcd_data"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "low.py").write_text("def f():\n    from . import high\n    return high._secret\n")
    (pkg / "high.py").write_text("from mmcd_data.low import f\n")
    modules = {
        "mmcd_data": pkg / "__init__.py",
        "mmcd_data.low": pkg / "low.py",
        "mmcd_data.high": pkg / "high.py",
    }
    assert imports_of("mmcd_data.low", modules) == {"mmcd_data.high", "mmcd_data.high._secret"}
    assert imports_of("mmcd_data.high", modules) == {"mmcd_data.low"}
