"""recipes/levers.sh, the lever table's grid: every row's training command parses against the
recipe's config (a misspelt --set key fails here, not hours into a run), rows are unique, each
changes what its name says against the same baseline, and the budget is the row's windows.
The runs themselves (hours each) are not run here: see the README's *Training levers*."""

import os
import shlex
import subprocess
from pathlib import Path

import pytest

from tests.recipe_loader import load_recipe

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rows():
    out = subprocess.run(["bash", str(ROOT / "recipes" / "levers.sh")], capture_output=True, text=True,
                         env={**os.environ, "ROWS_ONLY": "1"}, cwd=ROOT, timeout=60, check=True).stdout
    parsed = {}
    for line in out.splitlines():
        name, cmd = line.split(": ", 1)
        parsed[name] = shlex.split(cmd)
    return parsed


def test_every_row_parses_against_the_recipe_config(rows):
    train_wam = load_recipe("train_wam")
    assert len(rows) >= 10
    for name, argv in rows.items():
        assert argv[:2] == ["python", "recipes/train_wam.py"], name
        cfg, resume = train_wam.parse_config(argv[2:])
        assert not resume
        windows = int(name.rsplit("_", 1)[1].removesuffix("k")) * 1000
        assert cfg.train.max_steps * cfg.train.batch_size == windows, name
        assert cfg.out == f"runs/levers/{name}"


def test_rows_change_one_thing_against_the_baseline(rows):
    train_wam = load_recipe("train_wam")
    cfgs = {n: train_wam.config_to_dict(train_wam.parse_config(a[2:])[0]) for n, a in rows.items()}

    def diff(a, b):
        out = {}
        for sec in a:
            if isinstance(a[sec], dict):
                out.update({f"{sec}.{k}": b[sec][k] for k in a[sec] if a[sec][k] != b[sec][k]})
        return out

    base = cfgs["baseline_20k"]
    assert base["ema"]["kind"] == "off" and base["optim"]["min_lr_ratio"] == 0.1  # the shipped recipe
    assert diff(base, cfgs["ema_20k"]) == {"ema.kind": "warmup"}
    assert diff(base, cfgs["landing_20k"]) == {"optim.min_lr_ratio": 0.01}
    assert diff(cfgs["ema_landing_20k"], cfgs["demos200_20k"]) == {"data.root": "data/tc200"}
    assert diff(cfgs["ema_landing_20k"], cfgs["time_beta_20k"]) == {"loss.time_sampling": "beta"}
    assert diff(cfgs["ema_landing_20k"], cfgs["lr1e-4_20k"]) == {"optim.lr": 0.0001}
    for name, cfg in cfgs.items():  # all rows on the same codec, at lr 5e-4 unless an lr row
        assert cfg["model"]["codec"] == "runs/codec_tc50/codec"
        assert name.startswith("lr") or cfg["optim"]["lr"] == 0.0005, name
