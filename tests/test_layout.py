"""The codebase's shape: imports run one way, methods are dispatched from one table, the README
names what exists, and the refactored stages still produce the recorded tiny-preset outputs."""

import ast
import re
from pathlib import Path

import pytest

import phaseplan as pp
import tiny_checksums

REPO = Path(__file__).resolve().parents[1]
TOP = sorted(p for p in REPO.glob("*.py"))
OWN = {p.stem for p in TOP}
PIPELINE = [
    "flags",
    "conveyor",
    "lerobot_io",
    "metrics",
    "data",
    "phaseplan",
    "trainer",
    "pretrain",
    "train_planner",
    "speed",
    "train_actions",
    "evaluate",
    "reproduce",
    "diagnose_plan",
    "serve",
    "simulate",
    "diagnose",
]  # the order a reader walks: world -> ... -> execution


def project_imports(path):
    """Every project module a file imports, at module level or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
    return found & OWN


def test_imports_have_no_cycle_and_follow_the_pipeline():
    graph = {p.stem: project_imports(p) - {p.stem} for p in TOP}
    state = {}

    def visit(m, stack):
        state[m] = "open"
        for n in graph[m]:
            if state.get(n) == "open":
                pytest.fail("import cycle: " + " -> ".join(stack + [m, n]))
            if n not in state:
                visit(n, stack + [m])
        state[m] = "done"

    for m in graph:
        if m not in state:
            visit(m, [])
    order = {m: i for i, m in enumerate(PIPELINE)}
    for m, deps in graph.items():
        for n in deps:
            if m in order and n in order:
                assert order[n] < order[m], f"{m}.py imports {n}.py, which comes later in the pipeline"


NAMES = "|".join(re.escape(m) for m in pp.METHODS)
COMPARISON = re.compile(
    rf"""(==|!=)\s*["']({NAMES})["']|["']({NAMES})["']\s*(==|!=|in\b|not\s+in\b)"""
    rf"""|(?<!for )\b\w+\s+(not\s+)?in\s*[(\[{{]\s*["']({NAMES})["']"""
)


def test_no_method_name_is_compared_outside_the_method_table():
    table = pp.__file__
    hits = []
    for path in TOP + [t for t in sorted((REPO / "tests").glob("*.py")) if t.name != Path(__file__).name]:
        text = path.read_text()
        if str(path) == table:  # the table itself names them
            start, end = text.index("METHOD_TABLE = ("), text.index("METHODS = {m.name")
            text = text[:start] + "\n" * text[start:end].count("\n") + text[end:]
        hits += [f"{path.name}:{n}: {ln.strip()}" for n, ln in enumerate(text.splitlines(), 1) if COMPARISON.search(ln)]
    assert not hits, "dispatch on a method's name instead of its METHOD_TABLE entry:\n" + "\n".join(hits)


def test_the_comparison_check_can_see_a_comparison():
    assert COMPARISON.search('if cfg.method == "oracle":') and COMPARISON.search('m in ("phaseplan", "unfrozen")')
    assert not COMPARISON.search('for method in ("original", "phaseplan"):')


def test_readme_lists_the_methods_from_the_table_and_names_every_file():
    readme = (REPO / "README.md").read_text()
    assert pp.method_table_markdown() in readme, "README's method list is not phaseplan.method_table_markdown()"
    for path in TOP:
        assert f"`{path.name}`" in readme, f"README's file table does not name {path.name}"


def test_tiny_outputs_match_the_recorded_checksums(reproduced):
    """Weights of every stage and evaluate.py's numbers, bit for bit, as recorded before the layout
    change (tests/tiny_checksums.py), per machine kind. Float results are only bit-identical on the
    same CPU model and torch build, so on a kind the record lacks this compares nothing and says so."""
    here, entries = tiny_checksums.machine(), tiny_checksums.recorded()
    record = next((e for e in entries if here in e["machines"]), None)
    if record is None:
        pytest.skip(f"recorded on {[m for e in entries for m in e['machines']]}, this is {here}")
    now = tiny_checksums.summarize(reproduced[0])
    assert record["weights"].keys() <= now["weights"].keys(), "a recorded run is no longer made"
    # every run and number recorded then is the same now (runs and numbers added since are not compared)
    assert {k: now["weights"][k] for k in record["weights"]} == record["weights"]
    diff = {k: (v, now["metrics"].get(k)) for k, v in record["metrics"].items() if now["metrics"].get(k) != v}
    assert not diff, list(diff.items())[:5]
