"""Imports run one way: ``pact_rl.collectors`` uses ``pact_rl.modules``, never the reverse."""

import ast
from pathlib import Path

MODULES = Path(__file__).resolve().parents[2] / "modules"  # installs as pact_rl.modules


def collectors_imports(path: Path) -> list[str]:
    """Every import of ``pact_rl.collectors`` in ``path`` (absolute, or relative: ``..collectors``)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level == 2:  # from ..x: pact_rl.x
                base = f"pact_rl.{base}" if base else "pact_rl"
            names = [base] + ([f"{base}.{a.name}" for a in node.names] if base == "pact_rl" else [])
        else:
            continue
        found += [f"{path.name}:{node.lineno} {n}" for n in names
                  if n == "pact_rl.collectors" or n.startswith("pact_rl.collectors.")]
    return found


def test_no_module_imports_the_collectors():
    files = sorted(MODULES.rglob("*.py"))
    assert len(files) > 10
    assert [hit for f in files for hit in collectors_imports(f)] == []


def test_the_contract_is_one_object_under_both_names():
    from pact_rl.collectors import controller, review
    from pact_rl.modules import review_contract

    for name in ("Reviewer", "ReviewRequest", "ReviewAnswer", "ReviewFault", "CancelToken", "CHECKPOINTS"):
        assert getattr(review, name) is getattr(review_contract, name), name
    assert controller.CHECKPOINTS is review_contract.CHECKPOINTS
