"""The project's structure: imports flow one way through the layers, tuning and the notebooks use
public names only, every function the docs name exists, nothing refers outside the repository."""

import ast
import importlib
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
PACKAGE = ROOT / "uasnn_jax"
LAYERS = ("physics", "control", "sim", "analysis", "studies", "output")  # each may import only earlier ones
# the foundation (containers, XLA's flags, process settings) sits below every layer
RANK = ({name: i for i, name in enumerate(LAYERS)}
        | {"_pytree": -1, "backend": -1, "runtime": -1, "program_store": -1}
        | {"cli": len(LAYERS), "__main__": len(LAYERS) + 1})
MAX_FUNCTION_LINES = 60  # a function longer than this is split into named helpers
PUBLIC_API_SIZE = 22  # the user's nouns and verbs; everything else from its layer


def _layer_of_module(path: Path):
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_layers(path: Path):
    """The layers a module imports from (relative and absolute uasnn_jax imports)."""
    tree = ast.parse(path.read_text())
    here = path.relative_to(PACKAGE).parts[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(here[: len(here) - (node.level - 1)]) if node.level > 1 else list(here)
                parts = base + (node.module.split(".") if node.module else [])
                if not parts:  # "from . import x" at the top level
                    parts = [alias.name for alias in node.names]
            elif node.module and node.module.split(".")[0] == "uasnn_jax":
                parts = node.module.split(".")[1:] or [alias.name for alias in node.names]
            else:
                continue
            yield parts[0], node.lineno
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("uasnn_jax."):
                    yield alias.name.split(".")[1], node.lineno


def test_layers_import_only_earlier_layers():
    bad = []
    for path in PACKAGE.rglob("*.py"):
        if path == PACKAGE / "__init__.py":
            continue  # the top level re-exports the public API
        layer = _layer_of_module(path)
        for target, line in _imported_layers(path):
            if target not in RANK:
                continue
            if RANK[target] > RANK[layer]:
                bad.append(f"{path.relative_to(ROOT)}:{line} ({layer}) imports {target}")
    assert not bad, "\n".join(bad)


def _public_names_of(module_name):
    module = importlib.import_module(module_name)
    return set(getattr(module, "__all__", ()))


def _uasnn_imports(source: str):
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "uasnn_jax":
            yield node.module, [a.name for a in node.names], node.lineno
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("uasnn_jax"):
                    yield a.name, None, node.lineno


def _notebook_sources():
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        cells = json.loads(path.read_text())["cells"]
        yield path, "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")


def test_tuning_and_notebooks_use_public_names_only():
    """Imports from uasnn_jax or one of its layer packages, of names in that package's __all__."""
    sources = [(p, p.read_text()) for p in (ROOT / "tuning").glob("*.py")] + list(_notebook_sources())
    bad = []
    for path, source in sources:
        for module, names, line in _uasnn_imports(source):
            parts = module.split(".")
            if len(parts) > 2 or (len(parts) == 2 and parts[1] not in LAYERS):
                bad.append(f"{path.name}:{line} imports from the module {module} (use uasnn_jax or a layer package)")
                continue
            public = _public_names_of(module)
            for name in names or ():
                if name not in public:
                    bad.append(f"{path.name}:{line} imports {name} from {module}, not in its __all__")
    assert not bad, "\n".join(bad)


DOCS = ("docs/model.md", "docs/equations.md", "docs/assumptions.md", "docs/tuning.md", "docs/montecarlo.md",
        "README.md")
CODE_SPAN = re.compile(r"`((?:uasnn_jax\.|tuning\.)?(?:" + "|".join(LAYERS) + r"|tuning)\.[A-Za-z_][\w.]*)(?:\(\))?`")


def _resolve(dotted):
    parts = dotted.split(".")
    if parts[0] != "tuning":
        parts = ["uasnn_jax"] + [p for p in parts if p != "uasnn_jax"]
    for i in range(len(parts), 0, -1):  # the longest importable prefix, then attributes
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


def test_every_name_the_docs_cite_exists():
    missing = []
    count = 0
    for doc in DOCS:
        for dotted in CODE_SPAN.findall((ROOT / doc).read_text()):
            count += 1
            try:
                _resolve(dotted)
            except (AttributeError, ModuleNotFoundError):
                missing.append(f"{doc}: `{dotted}`")
    assert count > 50, count  # the docs do cite the code
    assert not missing, "\n".join(missing)


# the forbidden citations, assembled so that this file does not contain them itself
OUTSIDE = ("../" + "shared", "SP" + "EC §", "SP" + "EC.md", "SP" + "EC's")


def test_nothing_refers_outside_the_repository():
    """docs/model.md is the model's reference; no file cites the specification outside the repository."""
    bad = []
    for path in list(ROOT.glob("**/*.py")) + list(ROOT.glob("**/*.md")) + list(ROOT.glob("notebooks/*.ipynb")):
        if any(part.startswith(".") for part in path.relative_to(ROOT).parts):
            continue
        text = path.read_text(errors="ignore")
        for pattern in OUTSIDE:
            if pattern in text:
                bad.append(f"{path.relative_to(ROOT)}: {pattern}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("layer", LAYERS)
def test_every_layer_package_declares_its_public_names(layer):
    module = importlib.import_module(f"uasnn_jax.{layer}")
    public = getattr(module, "__all__", None)
    assert public, layer
    for name in public:
        assert hasattr(module, name), f"uasnn_jax.{layer}.{name}"


def test_no_function_is_longer_than_the_limit():
    long = []
    for path in sorted(PACKAGE.rglob("*.py")) + sorted((ROOT / "tuning").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {lines} lines")
    assert not long, "\n".join(long)


def test_the_top_level_api_is_small_and_complete():
    import uasnn_jax

    assert len(uasnn_jax.__all__) <= PUBLIC_API_SIZE, uasnn_jax.__all__
    for name in uasnn_jax.__all__:
        assert hasattr(uasnn_jax, name), name
    assert not hasattr(uasnn_jax, "summarize")  # one summary API: Summary.of(rollout)


def test_the_cli_and_records_do_not_import_the_plotting_stack():
    """``uasnn simulate`` builds the parser and reads records; neither needs matplotlib (the figures
    import it when they are drawn): checked in a fresh interpreter."""
    import subprocess
    import sys

    code = ("import sys, uasnn_jax.cli as cli; cli.build_parser(); "
            "from uasnn_jax.output import load_gains, write_json; import tuning.train; from tuning import train; "
            "assert callable(train) and not isinstance(train, type(sys)), train; "
            "print(sorted(m for m in ('matplotlib', 'matplotlib.pyplot') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
