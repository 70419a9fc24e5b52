"""Several renderers in one process: releasing one must not disturb the others (issue 19 §1).

Every env owns a GL context and a MuJoCo render context (``MjrContext``) whose GL object names
(offscreen framebuffer 1, its renderbuffers, textures...) are the same numbers in every context.
Freeing one env's ``MjrContext`` while another env's GL context was current deleted *that*
env's framebuffer, and its later frames stayed frozen at the last image drawn before. Each
test here releases one renderer beside a live one and compares the live one's frames, step for
step, with the same episode rendered in a fresh process.
"""

import gc
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pact_rl.envs import make_env, make_expert
from pact_rl.envs.replay import SimReplayer

ROOT = Path(__file__).resolve().parents[2]
TASK, SEED, OTHER_SEED, SIZE, STEPS = "transfer_cube", 1002, 1001, 48, 60


def _make(seed, **kwargs):
    return make_env(TASK, cameras=("top",), image_size=SIZE, seed=seed, **kwargs)


def _top(td):
    return td["observation", "image", "top"].numpy().copy()


def _expert_frames(env, steps, td=None, expert=None, on_step=None):
    """Frames of an expert episode of ``env`` (from a fresh reset unless ``td`` is given)."""
    if td is None:
        td = env.reset()
        expert = make_expert(env.dm_env)
        expert.reset()
    frames = [_top(td)]
    for t in range(steps):
        td["action"] = torch.as_tensor(expert.next_action(), dtype=torch.float32)
        td = env.step(td)["next"]
        frames.append(_top(td))
        if on_step is not None:
            on_step(t, td)
    return np.stack(frames)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The episode's frames, rendered in a fresh process with one env only."""
    out = tmp_path_factory.mktemp("render_lifetimes") / "reference.npz"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    subprocess.run([sys.executable, "-m", "tests.envs.test_render_lifetimes", str(out)],
                   cwd=ROOT, env=env, check=True, timeout=600)
    frames = np.load(out)["frames"]
    assert frames.shape == (STEPS + 1, 3, SIZE, SIZE)
    assert np.abs(frames[-1].astype(int) - frames[0]).mean() > 1.0  # the arms move
    return frames


def _release(obj, how):
    if how == "close":
        obj.close()


@pytest.mark.parametrize("how", ["del", "close"])
@pytest.mark.parametrize("released", ["older", "newer"])
def test_releasing_one_env_leaves_another_rendering(reference, released, how):
    if released == "older":
        other = _make(OTHER_SEED)
        other.reset()
        live = _make(SEED)
        td = live.reset()
    else:
        live = _make(SEED)
        td = live.reset()
        other = _make(OTHER_SEED)
        other.reset()
    # both envs have drawn a frame, so both hold GL contexts; now let one go
    _release(other, how)
    del other
    gc.collect()
    expert = make_expert(live.dm_env)
    expert.reset()
    np.testing.assert_array_equal(_expert_frames(live, STEPS, td, expert), reference)
    live.close()


@pytest.mark.parametrize("how", ["del", "close"])
def test_replayers_and_envs_released_beside_each_other(reference, how):
    """A reviewer-style ``SimReplayer`` beside a running env: a short-lived env released while the
    replayer is current (recipes/forecast_quality.py's order) must not freeze the replayer, and the
    replayer released while the env is current must not freeze the env."""
    env = _make(SEED, sim_state=True)
    held = {}

    def restore_matches(td):
        ts = held["rep"].restore(td["episode_seed"], td["sim", "state"], td["sim", "step"])
        np.testing.assert_array_equal(ts.observation["images"]["top"], _top(td).transpose(1, 2, 0))

    def on_step(t, td):
        if t in (5, 30):  # a replayer is built and draws a decision point
            held["rep"] = SimReplayer(TASK, cameras=("top",), image_size=SIZE)
            restore_matches(td)
        elif t in (6, 31):  # the env has drawn since: a side env is built, drawn and released
            side = _make(OTHER_SEED)
            side.reset()
            restore_matches(td)  # the replayer draws last
            _release(side, how)
            del side
            gc.collect()
        elif t in (7, 32):  # the replayer still follows its physics
            restore_matches(td)
        elif t in (8, 33):  # the env has drawn since: the replayer goes
            _release(held.pop("rep"), how)
            gc.collect()

    frames = _expert_frames(env, STEPS, on_step=on_step)
    np.testing.assert_array_equal(frames, reference)
    env.close()


if __name__ == "__main__":  # the reference episode, alone in a fresh process
    _env = _make(SEED)
    np.savez(sys.argv[1], frames=_expert_frames(_env, STEPS))
