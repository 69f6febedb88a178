"""The repository's layout: imports flow one way (no cycle among the project's modules, whatever
the import's place: top level, function or `if TYPE_CHECKING`; no back-arrow between the top-level
pipeline and its packages; no test file importing another), files stay readable in one sitting,
and the text explains the project alone (no machine path, no word about how it was made, every
link and image of the docs inside the repository, every test the README cites defined)."""
import ast
import functools
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("datasets", "training", "evaluation", "tools", "levers")
TOP_LEVEL_LINES, PACKAGE_LINES = 460, 660   # the conventions' ~420 and ~600, with a tenth of slack


def tracked(*suffixes: str) -> list[str]:
    """The repository's files (git ls-files) whose names end with one of `suffixes`."""
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True).stdout.split()
    return [f for f in files if f.endswith(suffixes)]


def project_modules(root: Path = REPO) -> dict[str, Path]:
    """Dotted module name -> file, for every Python file of the project outside tests/."""
    mods = {}
    for p in root.rglob("*.py"):
        rel = p.relative_to(root)
        if rel.parts[0] in ("tests", "runs") or any(part.startswith(".") for part in rel.parts):
            continue
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p
    return mods


def imported_names(path: Path) -> list[str]:
    """Every absolute module name a file imports, anywhere in it (`from m import a` gives m, m.a)."""
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names += [node.module] + [f"{node.module}.{a.name}" for a in node.names]
    return names


def import_edges(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the project modules it imports anywhere in its file (longest matching name)."""
    edges = {m: set() for m in mods}
    for m, path in mods.items():
        for n in imported_names(path):
            while n and n not in mods:
                n = n.rpartition(".")[0]
            if n and n != m:
                edges[m].add(n)
    return edges


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the graph as a path [a, ..., a], or None (depth-first, in sorted order)."""
    state = {}

    def visit(m, path):
        state[m] = "open"
        for n in sorted(edges[m]):
            if state.get(n) == "open":
                return path[path.index(n):] + [n]
            if n not in state and (cycle := visit(n, path + [n])):
                return cycle
        state[m] = "done"
        return None

    for m in sorted(edges):
        if m not in state and (cycle := visit(m, [m])):
            return cycle
    return None


def unit_back_arrows(edges: dict[str, set[str]]) -> list[str]:
    """Units are the top-level modules and the packages (a module's first dotted name). A package
    module may import top-level modules and its own package, a top-level module may import
    packages, but no two units may import each other, nor go round in a longer cycle. -> one line
    per offending pair (which modules make each arrow), then a longer unit cycle if any."""
    arrows: dict[tuple[str, str], list[str]] = {}
    for a, targets in edges.items():
        for b in sorted(targets):
            ua, ub = a.split(".")[0], b.split(".")[0]
            if ua != ub:
                arrows.setdefault((ua, ub), []).append(f"{a} imports {b}")
    found = [f"{u} <-> {v}: " + "; ".join(arrows[u, v] + arrows[v, u])
             for u, v in sorted(arrows) if u < v and (v, u) in arrows]
    units = {u for pair in arrows for u in pair}
    cycle = find_cycle({u: {v for (a, v) in arrows if a == u} for u in units})
    if cycle and len(cycle) > 3:
        found.append("unit cycle: " + " -> ".join(cycle))
    return found


@functools.cache
def repo_edges() -> dict[str, set[str]]:
    return import_edges(project_modules())


# --------------------------------------------------------------------------- imports

def test_imports_have_no_cycle():
    edges = repo_edges()
    assert {"data", "mapexpert", "train", "eval", "datasets.toy_world", "training.checkpoint"} <= set(edges)
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_checker_finds_a_cycle(tmp_path):
    """The edge reader sees imports inside functions and TYPE_CHECKING blocks."""
    (tmp_path / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import b\n")
    (tmp_path / "b.py").write_text("def f():\n    from a import x\n")
    edges = import_edges({"a": tmp_path / "a.py", "b": tmp_path / "b.py"})
    assert edges == {"a": {"b"}, "b": {"a"}} and find_cycle(edges) == ["a", "b", "a"]


def test_no_back_arrow_between_the_pipeline_and_its_packages():
    found = unit_back_arrows(repo_edges())
    assert found == [], "\n".join(found)


def test_the_back_arrow_checker_reports_pairs_and_unit_cycles(tmp_path):
    """Acyclic modules that still go back and forth between units: eval -> pkg.io and pkg.curve ->
    eval are a pair; a -> pkg.x, pkg.y -> b, b -> a a longer unit cycle; top -> pkg.z -> lib none."""
    files = {"eval.py": "import pkg.io\n", "pkg/__init__.py": "", "pkg/io.py": "",
             "pkg/curve.py": "def f():\n    import eval\n",
             "a.py": "from pkg import x\n", "pkg/x.py": "", "pkg/y.py": "import b\n", "b.py": "import a\n",
             "top.py": "import pkg.z\n", "pkg/z.py": "import lib\n", "lib.py": ""}
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text(text)
    edges = import_edges(project_modules(tmp_path))
    assert find_cycle(edges) is None
    assert unit_back_arrows(edges) == ["eval <-> pkg: eval imports pkg.io; pkg.curve imports eval",
                                       "unit cycle: a -> pkg -> b -> a"]


def lever_back_doors(edges: dict[str, set[str]]) -> list[str]:
    """Imports of a lever module by name from outside levers/: levers/__init__.py is their one seam
    (`import levers`, `from levers import x`), so the paper's modules read the paper alone."""
    return [f"{m} imports {n}" for m, targets in sorted(edges.items()) if m.split(".")[0] != "levers"
            for n in sorted(targets) if n.startswith("levers.")]


def test_the_levers_are_reached_through_their_seam_alone():
    edges = repo_edges()
    assert {"levers", "levers.denoising", "levers.mask_head", "levers.pv_seg"} <= set(edges)
    assert {"levers"} <= edges["mapexpert"] and {"levers"} <= edges["losses"]
    assert lever_back_doors(edges) == []


def test_the_seam_checker_finds_a_back_door(tmp_path):
    files = {"levers/__init__.py": "from levers.dn import x\n", "levers/dn.py": "x = 1\n",
             "model.py": "import levers\nfrom levers import x\n", "loss.py": "from levers.dn import x\n"}
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text(text)
    assert lever_back_doors(import_edges(project_modules(tmp_path))) == ["loss imports levers.dn"]


def test_no_test_file_imports_another():
    """Shared test helpers live in tests/conftest.py; the project imports no test code."""
    tests = {p.stem for p in (REPO / "tests").glob("test_*.py")} | {"conftest"}
    bad = [f"{f} imports {n}" for f in tracked(".py")
           for n in imported_names(REPO / f) if n.split(".")[0] in tests
           and not (f.startswith("tests/") and n.split(".")[0] == "conftest")]
    assert bad == []


def test_files_stay_under_the_line_limits():
    long = []
    for f in tracked(".py"):
        limit = PACKAGE_LINES if f.split("/")[0] in PACKAGES else TOP_LEVEL_LINES
        if not f.startswith("tests/") and (n := len((REPO / f).read_text().splitlines())) > limit:
            long.append(f"{f}: {n} lines > {limit}")
    assert long == []


@pytest.mark.slow
def test_an_editable_install_runs_from_the_root_and_shadows_nothing(tmp_path):
    """The README's install: in a fresh virtual environment `pip install -e .` installs the project's
    metadata and no module (pyproject.toml), so `python -c "import ..."` finds the flat modules from
    the repository's root and nothing of them elsewhere, where `config` or `eval` would shadow."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
    python = str(venv / "bin" / "python")
    subprocess.run([python, "-m", "pip", "install", "-q", "--no-deps", "-e", str(REPO)], check=True,
                   capture_output=True)
    here = subprocess.run([python, "-c", "import mapexpert, train, levers; print(mapexpert.__file__)"],
                          cwd=REPO, capture_output=True, text=True)
    assert here.returncode == 0 and Path(here.stdout.strip()) == REPO / "mapexpert.py", here.stderr
    away = subprocess.run([python, "-c", "import importlib.metadata as m; print(m.version('mapexpert'));"
                           "import config"], cwd=tmp_path, capture_output=True, text=True)
    assert away.stdout.strip() == "0.1.0" and "No module named 'config'" in away.stderr


# --------------------------------------------------------------------------- the text

MACHINE = re.compile(r"/work/|\.\./shared|/tmp/")
PROCESS = re.compile(r"(?<![\w-])sessions?\b|\bthe issue's\b|#issue-|\bissues? \d|\bthe bar\b(?! chart)",
                     re.IGNORECASE)


def test_no_text_names_a_machine_path_or_how_the_project_was_made():
    """README.md, docs/*.md, the code and the tests (this file names the patterns)."""
    hits = []
    for f in tracked(".py", ".md", ".toml", ".txt", ".cfg", "run"):
        if f == "tests/test_layout.py":
            continue
        for i, line in enumerate((REPO / f).read_text(errors="ignore").splitlines(), 1):
            if MACHINE.search(line) or (f.endswith((".py", ".md")) and PROCESS.search(line)):
                hits.append(f"{f}:{i}: {line.strip()}")
    assert hits == [], "\n".join(hits)


def anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens, -1, -2 ... on
    repeats."""
    seen: dict[str, int] = {}
    out = set()
    for title in re.findall(r"(?m)^#+ +(.+?) *#* *$", markdown):
        slug = re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")
        out.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
        seen[slug] = seen.get(slug, 0) + 1
    return out


def test_every_link_and_image_of_the_docs_is_in_the_repository():
    """Relative links and embedded images of README.md and docs/*.md name tracked files (or
    folders), and their #anchors name headings of the file they point to."""
    files = set(tracked(""))
    folders = {str(parent) for f in files for parent in Path(f).parents}
    docs = ["README.md"] + [f for f in files if f.startswith("docs/") and f.endswith(".md")]
    assert "docs/benchmarks.md" in docs
    bad = []
    for doc in docs:
        text = (REPO / doc).read_text()
        targets = re.findall(r"\]\(([^)\s]+)\)", text) + re.findall(r"<img [^>]*src=\"([^\"]+)\"", text)
        for target in targets:
            if re.match(r"[a-z]+:", target):                               # http:, https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            name = os.path.normpath(os.path.join(os.path.dirname(doc), path)) if path else doc
            if path and name not in files and name not in folders:
                bad.append(f"{doc}: {target} (no such file)")
            elif anchor and name.endswith(".md") and anchor not in anchors((REPO / name).read_text()):
                bad.append(f"{doc}: {target} (no such heading)")
    assert bad == [], "\n".join(bad)


def markdown_tables(text: str) -> list[list[list[str]]]:
    """The tables of a markdown text: each a list of rows (the header first, the separator dropped),
    each row its cells stripped."""
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(re.fullmatch(r":?-+:?", c) for c in cells):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    return tables


def test_every_benchmark_row_names_its_command_date_commit_and_box():
    """docs/benchmarks.md holds current figures only, each traceable: every table has the columns
    command, date, commit and box, and every row fills them (a commit is a hash)."""
    tables = markdown_tables((REPO / "docs" / "benchmarks.md").read_text())
    assert len(tables) >= 5
    for table in tables:
        header = [h.lower() for h in table[0]]
        assert {"command", "date", "commit", "box"} <= set(header), table[0]
        for row in table[1:]:
            got = dict(zip(header, row, strict=True))
            assert all(got[k] for k in ("command", "date", "commit", "box")), row
            assert re.fullmatch(r"\d{4}-\d{2}-\d{2}", got["date"]), row
            assert re.search(r"[0-9a-f]{7}", got["commit"]), row


def test_the_readme_cites_tests_that_exist():
    """Every `test_X.py::name` (or `::name` after it) in the README's paper-to-code table."""
    text = (REPO / "README.md").read_text()
    table = text[text.index("## Paper to code"):].split("\n## ")[0]
    cited, defined = 0, {}
    for row in table.splitlines()[2:]:
        if not row.startswith("|"):
            continue
        current = None
        for ref in re.findall(r"`((?:test_\w+\.py)?(?:::\w+)?)`", row.rstrip(" |").rsplit("|", 1)[1]):
            file, _, name = ref.partition("::")
            current = file or current
            assert current and (REPO / "tests" / current).is_file(), ref
            if name:
                if current not in defined:
                    tree = ast.parse((REPO / "tests" / current).read_text())
                    defined[current] = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
                assert name in defined[current], ref
                cited += 1
    assert cited > 50
