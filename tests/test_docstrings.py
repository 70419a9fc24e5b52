"""Every docstring example of the package runs and prints what it says (``doctest``).

The examples are found with ``doctest.DocTestFinder`` in every module of ``pact_rl`` (which
installs ``modules/`` as ``pact_rl.modules`` and ``collectors/`` as ``pact_rl.collectors``), one
test per docstring, so ``./dev test`` runs them like any other test. A code example written as a
literal block (``Usage::``) instead of ``>>>`` lines is refused: nothing would run it.
"""

import ast
import doctest
import importlib
import pkgutil
from pathlib import Path

import pytest

import pact_rl

OPTIONS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
# the lines that open a literal block of code; other ``::`` blocks are layouts, formulas or file trees
CODE_BLOCK_INTRODUCERS = ("Usage::", "Example::", "Examples::")


def package_modules() -> list[str]:
    """``pact_rl`` and all its submodules; ``modules/`` and ``collectors/`` are walked from their own
    folders (an editable install maps them there, outside ``pact_rl/``)."""
    names = set()
    for package in ("pact_rl", "pact_rl.modules", "pact_rl.collectors"):
        names.add(package)
        path = importlib.import_module(package).__path__
        names.update(info.name for info in pkgutil.walk_packages(path, prefix=f"{package}."))
    return sorted(names)


def docstring_examples() -> list[doctest.DocTest]:
    finder = doctest.DocTestFinder(exclude_empty=True)
    tests = []
    for name in package_modules():
        module = importlib.import_module(name)
        tests += [t for t in finder.find(module, name) if t.examples]
    return sorted(tests, key=lambda t: t.name)


EXAMPLES = docstring_examples()


def test_the_examples_are_found():
    # the modules known to carry examples today; a finder that silently finds nothing fails here
    names = {t.name for t in EXAMPLES}
    for expected in ("pact_rl.collectors.controller.select_prefix", "pact_rl.modules.actor.history_transform",
                     "pact_rl.collectors.execution.make_executor", "pact_rl.modules.actor.PactWAMPolicy.env_actor",
                     "pact_rl.pretrained", "pact_rl.modules.actor.load_policy", "pact_rl.envs.commands",
                     "pact_rl.envs.experts.base.ScriptedExpert", "pact_rl.collectors.evaluate.evaluate"):
        assert expected in names, (expected, sorted(names))


@pytest.mark.parametrize("test", EXAMPLES, ids=[t.name for t in EXAMPLES])
def test_docstring_example(test, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write (runs/...) write into a fresh folder
    runner = doctest.DocTestRunner(optionflags=OPTIONS)
    out = []
    result = runner.run(test, out=out.append, clear_globs=True)
    assert result.failed == 0, "".join(out)


def test_no_code_example_hides_in_a_literal_block():
    root = Path(pact_rl.__file__).resolve().parent.parent
    hits = []
    for folder in ("pact_rl", "modules", "collectors"):
        for path in sorted((root / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                    doc = ast.get_docstring(node) or ""
                    hits += [f"{path.relative_to(root)}: {line.strip()}" for line in doc.splitlines()
                             if line.strip().endswith(CODE_BLOCK_INTRODUCERS)]
    assert hits == [], "write these examples as doctests (>>>) so that they run: " + "; ".join(hits)
