"""The actor's history buffer (``history_transform``: TorchRL ``CatFrames(padding="same")``) holds
what a training window holds (``WindowSampler``): frames oldest -> newest with index -1 the current
one, the first frame repeated at reset, and in a batched env a sub-env that resets restarts from its
own first frame while the others continue. Each episode the env plays is replayed through the
sampler as a ``FrameSource`` and the two are compared frame by frame."""

import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv

from pact_rl.data.windows import WindowSampler, WindowSpec
from pact_rl.modules.actor import history_transform

CAM = "top"
IMAGE = ("observation", "image", CAM)
HISTORY = ("history", "image", CAM)


class CountingEnv(EnvBase):
    """An env whose image is a known function of (env id, episode, step): channels 0/1/2 hold
    10 + env id, episode, step, so every frame it emits is distinct and none is all zeros (a
    zero-padded buffer cannot pass for a repeated first frame). Episodes end after ``length`` steps."""

    def __init__(self, env_id: int, length: int):
        super().__init__(batch_size=[])
        self.env_id, self.length, self.episode, self.t = env_id, length, -1, 0
        self.observation_spec = Composite(observation=Composite(image=Composite(
            {CAM: Bounded(0, 255, (3, 2, 2), dtype=torch.uint8)})))
        self.action_spec = Bounded(-1.0, 1.0, (1,))
        self.reward_spec = Unbounded((1,))
        self.done_spec = Composite(done=Categorical(2, (1,), dtype=torch.bool),
                                   terminated=Categorical(2, (1,), dtype=torch.bool),
                                   truncated=Categorical(2, (1,), dtype=torch.bool))

    def _image(self) -> torch.Tensor:
        img = torch.empty(3, 2, 2, dtype=torch.uint8)
        img[0], img[1], img[2] = 10 + self.env_id, self.episode, self.t
        return img

    def _reset(self, tensordict=None, **kwargs):
        self.episode, self.t = self.episode + 1, 0
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict({IMAGE: self._image(), "done": false, "terminated": false, "truncated": false.clone()})

    def _step(self, tensordict):
        self.t += 1
        done = torch.tensor([self.t >= self.length])
        return TensorDict({IMAGE: self._image(), "reward": torch.zeros(1), "done": done,
                           "terminated": torch.zeros(1, dtype=torch.bool), "truncated": done.clone()})

    def _set_seed(self, seed):
        return seed


class PlayedEpisodes:
    """A ``FrameSource`` of the episodes in a rollout ``[E, steps]`` (one per sub-env segment between
    resets; each ends with the observation after its last step, so every step the env played is the
    current frame of one window), remembering at which rollout step each frame was current."""

    def __init__(self, rollout):
        self.frames, self.where, self.lengths = {}, {}, {}
        done = rollout.get(("next", "done")).squeeze(-1)  # [E, steps]
        for env in range(rollout.shape[0]):
            start = 0
            for t in range(rollout.shape[1]):
                if done[env, t] or t == rollout.shape[1] - 1:  # the frame after a done is the next reset
                    e = len(self.lengths)
                    self.frames[e] = torch.cat([rollout[env, start:t + 1].get(IMAGE),
                                                rollout[env, t].get(("next", *IMAGE))[None]])
                    self.where[e] = [(env, s) for s in range(start, t + 1)]
                    self.lengths[e] = t + 2 - start
                    start = t + 1

    def gather(self, episode, frames):
        frames = torch.as_tensor(frames)
        return TensorDict({IMAGE: self.frames[episode][frames],
                           "action": torch.zeros(len(frames), 1)}, batch_size=[len(frames)])


def assert_buffer_is_window_history(rollout, num_frames, stride=1):
    """For every (episode, t) with a window, the env's buffer at that step == the sampler's history."""
    source = PlayedEpisodes(rollout)
    sampler = WindowSampler(source, WindowSpec(history=num_frames, stride=stride, horizon=1), batch_size=1,
                            shuffle=False)
    pairs = sampler.index.pairs
    pairs = pairs[pairs[:, 1] < np.array([source.lengths[e] for e in pairs[:, 0]]) - 1]  # frames the env played
    batch = sampler.make_batch(pairs)
    assert len(pairs) == rollout.numel()  # one window per step played
    for i, (e, t) in enumerate(pairs.tolist()):
        env, step = source.where[e][t]
        buffer = rollout[env, step].get(HISTORY)  # [N, 3, H, W]
        window = batch[i].get(("history", *IMAGE))
        assert torch.equal(buffer[-1], rollout[env, step].get(IMAGE)), "index -1 must be the current frame"
        assert torch.equal(buffer, window), (  # (10 + env, episode, step) of each frame, oldest first
            f"sub-env {env}, step {step} (episode frame {t}): buffer frames "
            f"{buffer[:, :, 0, 0].tolist()} != window frames {window[:, :, 0, 0].tolist()}")
    return source


@pytest.mark.parametrize("stride", [2, 3])
def test_strided_history_buffer_equals_training_windows_across_resets_and_partial_resets(stride):
    """With action_stride S the buffer holds every S-th frame (t-(N-1)S .. t), as WindowSpec(stride=S)
    does: sub-env 0 ends every 5 steps, sub-env 1 every 11."""
    n = 4
    env = TransformedEnv(SerialEnv(2, [functools.partial(CountingEnv, 0, 5), functools.partial(CountingEnv, 1, 11)]),
                         history_transform((CAM,), n, stride=stride))
    try:
        assert env.observation_spec[HISTORY].shape == (2, n, 3, 2, 2)
        td = env.rollout(24, break_when_any_done=False)
    finally:
        env.close()
    done = td.get(("next", "done")).squeeze(-1)
    assert (done[0] & ~done[1]).any(), "the rollout must reset one sub-env while the other continues"
    assert td.get(HISTORY).shape == (2, 24, n, 3, 2, 2)
    assert_buffer_is_window_history(td, n, stride)
    steps = td.get(HISTORY)[..., 2, 0, 0]  # the step channel of each buffered frame
    assert steps[1, 9].tolist() == [max(9 - stride * k, 0) for k in (3, 2, 1, 0)]
    assert steps[0, 5].tolist() == [0, 0, 0, 0]  # sub-env 0's second episode starts afresh


def test_history_buffer_equals_training_windows_across_partial_resets():
    """Sub-env 0 ends every 3 steps, sub-env 1 every 7: at the steps where 0 resets, 1 continues."""
    n = 4
    env = TransformedEnv(SerialEnv(2, [functools.partial(CountingEnv, 0, 3), functools.partial(CountingEnv, 1, 7)]),
                         history_transform((CAM,), n))
    try:
        td = env.rollout(12, break_when_any_done=False)
    finally:
        env.close()
    done = td.get(("next", "done")).squeeze(-1)
    assert (done[0] & ~done[1]).any(), "the rollout must reset one sub-env while the other continues"
    assert td.get(HISTORY).shape == (2, 12, n, 3, 2, 2)
    source = assert_buffer_is_window_history(td, n)
    assert len(source.lengths) >= 5  # four episodes of sub-env 0 and two of sub-env 1
    # known answers: at reset the buffer repeats the first frame; sub-env 0's second episode starts at
    # step 3 while sub-env 1 is at its step 3 with a full history of frames 0..3
    steps = td.get(HISTORY)[..., 2, 0, 0]  # [2, 12, N], the step channel of every buffered frame
    ep = td.get(HISTORY)[..., 1, 0, 0]
    assert steps[0, 0].tolist() == [0, 0, 0, 0] and steps[0, 2].tolist() == [0, 0, 1, 2]
    assert steps[0, 3].tolist() == [0, 0, 0, 0] and ep[0, 3].tolist() == [1, 1, 1, 1]
    assert steps[1, 3].tolist() == [0, 1, 2, 3] and ep[1, 3].tolist() == [0, 0, 0, 0]
    assert steps[1, 8].tolist() == [0, 0, 0, 1] and ep[1, 8].tolist() == [1, 1, 1, 1]


@pytest.mark.parametrize("num_frames", [1, 5])
def test_history_buffer_pads_with_the_first_frame(num_frames):
    """Before the episode has N frames, the missing ones are copies of frame 0 (WindowSpec's pad rule)."""
    env = TransformedEnv(CountingEnv(0, 100), history_transform((CAM,), num_frames))
    td = env.rollout(3)
    frames, pad = WindowSpec(history=num_frames).history_frames(np.arange(3))  # [3, N], clipped at 0
    assert td.get(HISTORY)[:, :, 2, 0, 0].tolist() == frames.tolist()  # the step of each buffered frame
    assert torch.equal(td.get(HISTORY), td.get(IMAGE)[torch.from_numpy(frames)])  # the frames themselves
    assert pad.any() == (num_frames > 1)


# ----------------------------------------------------------------------- the shipped policy as a TorchRL actor
SHIPPED = "tiny-transfer-cube"


@pytest.fixture(scope="module")
def shipped_policy():
    from pact_rl.modules.actor import load_policy

    return load_policy(SHIPPED, generator=torch.Generator().manual_seed(0))


def test_load_policy_accepts_a_shipped_name_and_its_folder(shipped_policy):
    from pact_rl import pretrained
    from pact_rl.modules.actor import PactWAMPolicy, load_policy

    assert isinstance(shipped_policy, PactWAMPolicy)
    assert shipped_policy.action_stride == 4 and shipped_policy.cameras == ("top",)
    assert shipped_policy.metadata == pretrained.policy_info(SHIPPED)  # the shipped folder's policy.json
    by_folder = load_policy(pretrained.path(SHIPPED))
    assert torch.equal(next(by_folder.parameters()), next(shipped_policy.parameters()))


def test_load_policy_refuses_an_unknown_name_listing_the_shipped_ones(tmp_path):
    from pact_rl import pretrained
    from pact_rl.modules.actor import load_policy

    with pytest.raises(FileNotFoundError,
                       match=r"'tiny-transfer-cub'.*no such directory.*shipped: .*tiny-transfer-cube"):
        load_policy("tiny-transfer-cub")
    with pytest.raises(pretrained.CheckpointNotFound, match="shipped: "):
        load_policy(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="policy.json not found"):  # a folder that is not a checkpoint
        load_policy(tmp_path)


def test_env_actor_protocols_replan_after_their_prefix_at_the_policy_stride(shipped_policy):
    from torchrl.modules import MultiStepActorWrapper

    from pact_rl.collectors import planner
    from pact_rl.envs import commands
    from pact_rl.modules.actor import FIXED_PREFIX

    assert FIXED_PREFIX == planner.PROTOCOL_HORIZON  # the one table pact_rl.modules cannot import
    assert (commands.ENV_CHUNK_KEY, commands.CHUNK_KEY) == (planner.ENV_CHUNK_KEY, planner.CHUNK_KEY)
    for protocol, prefix in FIXED_PREFIX.items():
        actor = shipped_policy.env_actor(protocol)
        assert isinstance(actor, MultiStepActorWrapper)
        assert (actor.n_steps, actor.replan_interval) == (16 * 4, prefix * 4)
        assert actor.chunk_keys == [("vla_action", "env_chunk")] and actor.action_keys == ["action"]
    with pytest.raises(ValueError,
                       match=r"protocol: expected one of \['full', 'fixed12', 'fixed6'\], got 'pr'.*make_executor"):
        shipped_policy.env_actor("pr")


def test_env_actor_runs_one_chunk_as_64_stride_correct_commands_equal_to_the_executors(shipped_policy):
    """The shipped S = 4 policy through ``env_actor("full")`` in a plain TorchRL rollout: one decision
    over 64 env steps; command 4j+3 is c_j, the steps between move linearly from c_{j-1} (so no step
    jumps more than a quarter of |c_j - c_{j-1}|), and the 64 commands are the executor's
    ``("vla_action", "env_chunk")`` for the same noise and seed."""
    from torchrl.envs import SerialEnv, TransformedEnv

    from pact_rl.collectors.execution import make_batched_env, make_executor
    from pact_rl.envs import make_env

    policy = shipped_policy
    env = TransformedEnv(SerialEnv(1, lambda: make_env("transfer_cube", cameras=("top",), image_size=96, seed=0)),
                         policy.env_transform())
    calls = []
    hook = policy.register_forward_hook(lambda *_: calls.append(1))
    try:
        policy.sampler.generator.manual_seed(0)
        td = env.rollout(64, policy.env_actor("full"))
    finally:
        hook.remove()
        env.close()
    assert len(calls) == 1 and td["counter"][0, :, 0].tolist() == list(range(1, 65))
    actions, start = td["action"][0], td["observation", "last_command"][0, 0]  # [64, 14]; the start pose
    chunk = td["vla_action", "chunk"][0, 0]  # [16, 14], the decision's policy-rate commands
    assert torch.equal(actions[3::4], chunk)  # u_{4j+3} = c_j
    jumps = torch.diff(torch.cat([start[None], actions]), dim=0).abs()  # [64, 14]
    per_interval = torch.diff(torch.cat([start[None], chunk]), dim=0).abs() / 4  # |c_j - c_{j-1}| / S
    assert (jumps <= per_interval.repeat_interleave(4, 0) + 1e-6).all()
    assert torch.equal(td["action"][0], td["vla_action", "env_chunk"][0, 0])  # one cached command per step

    batched = make_batched_env("transfer_cube", 1, cameras=("top",), image_size=96, seed=0,
                               history=policy.history_spec)
    try:
        policy.sampler.generator.manual_seed(0)
        ex = batched.rollout(1, make_executor(policy, "full", action_dim=14))
    finally:
        batched.close()
    assert torch.equal(ex["vla_action", "env_chunk"][0, 0], actions)


def test_previews_off_skips_the_decoder_and_changes_nothing_else(shipped_policy):
    """``policy.previews = False``: no ``("forecast", "image", cam)``, the same chunk and forecast
    latents for the same noise (the decoder draws nothing); the evaluation turns it off for the
    fixed-prefix protocols without recordings (``tests/collectors``)."""
    policy = shipped_policy
    g = torch.Generator().manual_seed(1)
    td = TensorDict({("history", "image", CAM): torch.randint(0, 256, (2, 16, 3, 96, 96), dtype=torch.uint8,
                                                                generator=g),
                     ("observation", "state"): torch.zeros(2, 14),
                     "language_instruction": ["transfer the cube"] * 2}, batch_size=[2])
    policy.sampler.generator.manual_seed(0)
    on = policy(td.clone())
    policy.previews = False
    try:
        policy.sampler.generator.manual_seed(0)
        off = policy(td.clone())
    finally:
        policy.previews = True
    assert ("forecast", "image", CAM) in on.keys(True) and ("forecast", "image", CAM) not in off.keys(True)
    assert torch.equal(on["vla_action", "chunk"], off["vla_action", "chunk"])
    assert torch.equal(on["forecast", "latents", CAM], off["forecast", "latents", CAM])
    with pytest.raises(TypeError, match="previews: expected a bool"):
        policy.previews = "no"
