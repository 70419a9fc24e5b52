"""What the README tells a newcomer must be true of this clone: its Layout lists every recipe, the
shipped checkpoints and the demo; it names no issue or design-note section a clone does not contain;
every place that quotes the shipped model's success quotes the one evaluation its record holds."""

import re
from pathlib import Path

from pact_rl import pretrained

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def layout_block() -> str:
    section = README.split("## Layout", 1)[1]
    return section.split("```", 2)[1]


def test_layout_lists_every_recipe_pretrained_and_the_demo():
    block = layout_block()
    recipes = sorted(p.name for p in (ROOT / "recipes").iterdir()
                     if p.suffix in (".py", ".sh") and not p.name.startswith("_"))
    missing = [name for name in recipes if name not in block]
    assert not missing, f"README Layout does not list recipes/{missing}"
    for entry in ("pretrained/", "demo.py", "cli.py", "precision.py"):
        assert entry in block, f"README Layout does not list {entry}"


def test_no_reference_a_clone_does_not_contain():
    for pattern in (r"\bissue[- ]\d+", r"\bDESIGN\b", r"§\s*\d+(?!\.\d)"):
        hits = [m.group(0) for m in re.finditer(pattern, README, flags=re.IGNORECASE)]
        hits = [h for h in hits if not h.startswith("§III")]  # the paper's sections
        assert not hits, f"README names {hits!r}, which a clone does not contain"


def test_the_shipped_record_holds_one_evaluation_of_the_shipped_weights_and_the_readme_quotes_it():
    record = pretrained.info("tiny-transfer-cube")
    e = record["evaluation"]
    assert isinstance(e, dict), "record.json's evaluation must be one evaluation, not a list"
    assert e["proposer_options"]["checkpoint"] == "tiny-transfer-cube"  # the shipped weights, not a training checkpoint
    assert e["precision"]["bf16"] in (True, False)  # how it was computed is part of the figure
    figure = f"{e['successes']}/{e['episodes']}"
    lo, hi = (round(100 * x) for x in e["wilson_95"])
    demo = README.split("### The demo", 1)[1].split("\n## ", 1)[0]
    shipped = README.split("### The shipped model", 1)[1].split("\n### ", 1)[0]
    assert f"{e['successes']} of {e['episodes']}" in demo and f"[{lo}, {hi}]" in demo
    assert f"**Its figure: {figure}" in shipped and f"[{lo}, {hi}]" in shipped
    seeds = f"{e['seeds'][0]}–{e['seeds'][1]}"
    assert f"seeds\n{seeds}" in shipped or f"seeds {seeds}" in shipped
