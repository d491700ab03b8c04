"""The dependency rules of the house, checked on the source: one direction, no cycles.

- cellrt never imports a fake or a driver, except the code whose job is to start or drive them
  (the launchers of the fake cell and of the real drivers, the surrogate-plant tools and the
  benchmarks): the runtime, planner, twin, bus and log code meet drivers and fakes only through
  the contracts (messages, topics, the device contracts).
- drivers never import fakes: a real driver cannot depend on a stand-in.
- No import cycles (lazy imports included; `if TYPE_CHECKING:` imports are types, not dependencies).
"""

from __future__ import annotations

import import_graph

# The cellrt modules that start or drive drivers and fakes, and what of them each may import.
LAUNCHERS = {
    "cellrt.dryrun": ("fakes.",),  # the dry run's fake cell
    "cellrt.cli.job_commands": ("fakes.",),  # `cellrt fake-cell up`
    "cellrt.run_commands": ("drivers.",),  # `cellrt run` starts the real drivers from the cell file
    "cellrt.campaign_run": ("fakes.", "drivers."),  # a campaign starts the fake cell or the real drivers
    "cellrt.doe": ("fakes.plant",),  # `cellrt doe --simulate` runs the DOE on the surrogate plant
    "cellrt.cli.doe_commands": ("fakes.plant",),
    "cellrt.battery": ("fakes.plant",),  # the forming battery draws targets the plant can reach
    "cellrt.benchmarks.": ("fakes.", "drivers."),
}

# One direction between cellrt's packages: the model and the planner know nothing of the cell,
# the decision core knows no bus or log, the bus knows no log, and neither the bus nor the log
# code knows the command line, the runtime or the launchers that sequence them.
_UPPER = ("cellrt.cli", "cellrt.runtime", "cellrt.orchestration", "cellrt.dryrun", "cellrt.run_commands",
          "cellrt.campaign_run", "cellrt.resume", "cellrt.sequence")
LAYERS = {
    "cellrt.twin": ("cellrt.planning", "cellrt.cycle", "cellrt.bus", "cellrt.logs", *_UPPER),
    "cellrt.planning": ("cellrt.cycle", "cellrt.bus", "cellrt.logs", *_UPPER),
    "cellrt.cycle": ("cellrt.bus", "cellrt.logs", *_UPPER),
    "cellrt.bus": ("cellrt.logs", "cellrt.cycle", "cellrt.planning", "cellrt.twin", *_UPPER),
    "cellrt.logs": _UPPER,
}


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def test_cellrts_packages_depend_one_way():
    g = import_graph.build()
    bad = sorted(
        f"{a} imports {b}"
        for pkg, forbidden in LAYERS.items()
        for a, targets in g.edges.items() if _under(a, pkg)
        for b in targets if any(_under(b, f) for f in forbidden)
    )
    assert not bad, "a lower layer imports a higher one:\n" + "\n".join(bad)


def _allowed(importer: str, imported: str) -> bool:
    for prefix, targets in LAUNCHERS.items():
        if importer == prefix or (prefix.endswith(".") and importer.startswith(prefix)):
            return any(imported == t or (t.endswith(".") and imported.startswith(t)) for t in targets)
    return False


def test_cellrt_meets_drivers_and_fakes_only_in_their_launchers():
    g = import_graph.build()
    bad = sorted(
        f"{a} imports {b}"
        for a, targets in g.edges.items() if a.split(".")[0] == "cellrt"
        for b in targets if b.split(".")[0] in ("drivers", "fakes") and not _allowed(a, b)
    )
    assert not bad, "cellrt must meet drivers and fakes through the contracts only:\n" + "\n".join(bad)


def test_drivers_never_import_fakes():
    g = import_graph.build()
    bad = sorted(f"{a} imports {b}" for a, t in g.edges.items() if a.startswith("drivers") for b in t if b.startswith("fakes"))
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    cycles = import_graph.build().cycles()
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_graph_sees_lazy_imports_and_cycles(tmp_path):
    """The checker itself: a lazy import inside a function is an edge, a TYPE_CHECKING one is not."""
    for pkg in import_graph.PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "cellrt" / "a.py").write_text("def f():\n    from cellrt import b\n")
    (tmp_path / "cellrt" / "b.py").write_text("from cellrt.a import f\n")
    (tmp_path / "cellrt" / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from cellrt import a\n")
    (tmp_path / "cellrt" / "d.py").write_text("import fakes.x\n")
    (tmp_path / "fakes" / "x.py").write_text("")
    g = import_graph.build(tmp_path)
    assert g.cycles() == [["cellrt.a", "cellrt.b"]]
    assert "cellrt.a" not in g.edges["cellrt.c"]
    assert g.edges["cellrt.d"] == {"fakes.x"}
