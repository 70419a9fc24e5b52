"""Every ```python block of the README runs as written (so the README's snippets run in CI).

Each block is run on its own, in a fresh namespace, in a folder that holds what a reader of the
README has at that point: ``data/tc``, a small transfer_cube dataset recorded with
``pact_rl.data.record.collect`` (the README's ``pact-rl collect ... --out data/tc``). The shipped
model ships with the package; nothing is downloaded.
"""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
FENCE = re.compile(r"^```(\S*)[ \t]*$", re.MULTILINE)


def fenced_blocks(text: str) -> list[tuple[str, int, str]]:
    """``(language, first line number, source)`` of every fenced block of ``text``."""
    blocks, fences = [], list(FENCE.finditer(text))
    if len(fences) % 2:
        line = text[:fences[-1].start()].count("\n") + 1
        raise ValueError(f"README.md: expected every ``` fence closed, got one open from line {line}")
    for opening, closing in zip(fences[::2], fences[1::2]):
        line = text[:opening.start()].count("\n") + 2  # the block's first line
        blocks.append((opening.group(1), line, text[opening.end() + 1:closing.start()]))
    return blocks


BLOCKS = [(line, src) for lang, line, src in fenced_blocks(README.read_text()) if lang == "python"]


def test_the_readme_python_blocks_are_found():
    langs = {lang for lang, _, _ in fenced_blocks(README.read_text())}
    # a block fenced as py/python3/pycon would be skipped silently: the README spells it "python"
    assert not langs & {"py", "python3", "pycon", "ipython"}, langs
    sources = "\n".join(src for _, src in BLOCKS)
    assert len(BLOCKS) >= 3
    for snippet in ("make_env(", "open_dataset(", "policy.env_actor("):
        assert snippet in sources, snippet


@pytest.fixture(scope="module")
def reader_folder(tmp_path_factory):
    from pact_rl.data.record import collect

    root = tmp_path_factory.mktemp("readme")
    collect("transfer_cube", out=root / "data" / "tc", episodes=2, seed=0, cameras=("top",), image_size=32,
            vcodec="libx264")
    return root


@pytest.mark.parametrize("line, source", BLOCKS, ids=[f"README.md:{line}" for line, _ in BLOCKS])
def test_readme_python_block_runs(line, source, reader_folder, monkeypatch):
    monkeypatch.chdir(reader_folder)
    code = compile("\n" * (line - 1) + source, str(README), "exec")  # tracebacks give README.md's lines
    exec(code, {"__name__": "__readme__"})
