"""The PACT-WAM actor: history encoder -> joint flow sampler -> codec decoder, as one TorchRL actor.

``PactWAMPolicy`` is a ``TensorDictSequential`` of three TensorDict modules:

1. ``HistoryEncoder`` (``modules/history.py``): ``("history", "image", cam)`` uint8
   ``[B, N, 3, S, S]`` + ``"language_instruction"`` -> ``("context", "hidden")`` /
   ``("context", "mask")``;
2. ``JointFlowSampler`` (``modules/flow_sampler.py``): context -> ``("vla_action", "chunk")``
   float32 ``[B, T, d_a]`` in physical units (TorchRL's VLA chunk key) and, for the ``joint``
   variant, ``("forecast", "latents", cam)`` ``[B, T, K, d_v]``;
3. ``CodecDecoder`` (``modules/codec.py``), joint variant only: latents ->
   ``("forecast", "image", cam)`` float32 ``[B, T, 3, S, S]`` in [0, 1], the decoded previews of
   ``O_{t+1} .. O_{t+T}`` that Proposal Review shows its reviewers.

The policy's time step. ``action_stride`` S (``policy.json``, set by ``recipes/train_wam.py``'s
``model.action_stride``) is the number of env steps per policy step: the history holds every S-th
frame, and the chunk's 16 commands are S env steps apart, so a full chunk spans 16·S env steps.
``("vla_action", "chunk")`` stays the policy's 16 commands; :meth:`PactWAMPolicy.env_actor` and
``pact_rl.collectors`` expand them to env-rate commands (``pact_rl.envs.commands.expand_commands``)
and count Proposal Review's k and the fixed protocols in policy steps. A plain
``MultiStepActorWrapper(policy, n_steps=16)`` would play the 16 commands one per env step, S
times too fast: use ``policy.env_actor()``.

The history comes from the env: :func:`history_transform` is a TorchRL transform (an unsqueeze and
:class:`StridedCatFrames`, TorchRL's ``CatFrames`` with ``padding="same"`` that keeps every S-th
frame) that holds the last ``N`` policy-step frames of every camera under ``("history", "image",
cam)`` and repeats the earliest frame at episode start, as the training windows do
(``pact_rl.data.windows``). Executing chunks is the job of ``policy.env_actor(protocol)`` (a
``torchrl.modules.MultiStepActorWrapper`` over the env-rate commands: Full and the fixed
prefixes, in any TorchRL loop, on an env with ``policy.env_transform()``) or of
``pact_rl.collectors`` (every protocol, Proposal Review included, with a decision log); the
actor is called once per decision.

Checkpoints (written by ``recipes/train_wam.py``, read by :func:`load_policy`) are directories::

    policy.json           format, cameras, allocation, variant, action_dim, codec fingerprint, ...
    history/              save_history_encoder (incl. its frozen codec patch features)
    flow.safetensors/.json  save_flow
    codec.safetensors/.json save_codec (the decoder of the previews; its fingerprint is recorded)
    normalizers/action.json, normalizers/latents.<cam>.json

Shipped checkpoints (safetensors + JSON, the codec stored once) are ``pact_rl.pretrained`` folders,
loaded by name with ``pact_rl.pretrained.load``; :func:`policy_proposer` takes either kind, or a name.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.envs import CatFrames, Compose, InitTracker, UnsqueezeTransform
from torchrl.modules import MultiStepActorWrapper

from pact_rl.data.normalizers import Normalizer
from pact_rl.envs.commands import ENV_CHUNK_KEY, EnvRateCommands, LastCommand, initial_command_key
from pact_rl.modules.codec import CodecDecoder, TiTokVAE, codec_fingerprint, load_codec
from pact_rl.modules.flow import JointFlowSampler, load_flow
from pact_rl.modules.flow_sampler import check_temperature
from pact_rl.modules.history import HistoryEncoder, load_history_encoder
from pact_rl.options import Option
from pact_rl.precision import Bf16Choice, bf16_setting, resolve_bf16

__all__ = ["PactWAMPolicy", "StridedCatFrames", "history_transform", "save_policy", "load_policy",
           "policy_proposer", "POLICY_FORMAT", "check_stride"]

POLICY_FORMAT = "pact_rl.policy/1"
# policy steps executed per chunk by the protocols env_actor runs (pact_rl.collectors' PROTOCOL_HORIZON:
# this package cannot import it, tests/modules/test_actor.py checks the two agree)
FIXED_PREFIX = {"full": 16, "fixed12": 12, "fixed6": 6}
ACTION_MODE_OF_DIM = {14: "joint", 16: "ee"}


def check_stride(value, name: str = "action_stride") -> int:
    """``value`` as the int ``>= 1`` it must be, or a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: expected an int >= 1 (env steps per policy step), got {value!r}")
    return int(value)


class StridedCatFrames(CatFrames):
    """TorchRL's ``CatFrames`` keeping every ``stride``-th frame: ``N`` frames ``stride`` env
    steps apart, the newest last (``t-(N-1)·stride, ..., t-stride, t``).

    It buffers the last ``stride·(N-1)+1`` frames (``CatFrames`` with ``padding="same"``: at reset
    the buffer holds copies of the first frame, as training windows repeat frame 0 before an
    episode's start) and writes the strided selection; partial resets (``"_reset"``) reset only
    their elements. ``stride=1`` is plain ``CatFrames(N)``.
    """

    def __init__(self, N: int, stride: int = 1, *, dim: int, in_keys, out_keys, padding: str = "same"):
        self.num_frames, self.stride = int(N), check_stride(stride, "stride")
        super().__init__(self.stride * (self.num_frames - 1) + 1, dim=dim, in_keys=in_keys, out_keys=out_keys,
                         padding=padding)

    def _call(self, next_tensordict: TensorDictBase, _reset=None) -> TensorDictBase:
        next_tensordict = super()._call(next_tensordict, _reset=_reset)
        if self.stride > 1:
            for key in self.out_keys:
                frames = next_tensordict.get(key)
                idx = torch.arange(0, self.N, self.stride, device=frames.device)
                next_tensordict.set(key, frames.index_select(frames.ndim + self.dim, idx))
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        observation_spec = super().transform_observation_spec(observation_spec)
        if self.stride > 1:
            for key in self.out_keys:
                spec = observation_spec[key]
                shape = list(spec.shape)
                shape[self.dim] = shape[self.dim] // self.N * self.num_frames
                observation_spec[key] = type(spec)(shape=torch.Size(shape), dtype=spec.dtype, device=spec.device,
                                                   **({"low": spec.space.low.min(), "high": spec.space.high.max()}
                                                      if hasattr(spec.space, "low") else {}))
        return observation_spec


def history_transform(cameras: Sequence[str], num_frames: int, *, stride: int = 1,
                      in_prefix: tuple[str, ...] = ("observation", "image"),
                      out_prefix: tuple[str, ...] = ("history", "image")) -> Compose:
    """The history buffer as a TorchRL transform for the env.

    For each camera, ``(*in_prefix, cam)`` uint8 ``[*B, 3, H, W]`` -> ``(*out_prefix, cam)`` uint8
    ``[*B, num_frames, 3, H, W]``: the frames ``t-(num_frames-1)·stride, ..., t-stride, t``, oldest ->
    newest (index -1 = the current frame); ``stride`` is the policy's ``action_stride``. At reset the
    buffer holds copies of the first frame (``padding="same"``), so the earliest frame repeats until
    the episode is long enough: the training windows' padding (``WindowSpec.history_frames``).

    Examples:
        >>> from torchrl.envs import TransformedEnv, SerialEnv
        >>> from pact_rl.envs import make_env
        >>> env = TransformedEnv(SerialEnv(2, lambda: make_env("transfer_cube", cameras=("top",))),
        ...                      history_transform(("top",), 16))
        >>> env.reset()["history", "image", "top"].shape
        torch.Size([2, 16, 3, 96, 96])
    """
    if isinstance(cameras, str):
        cameras = (cameras,)
    cameras = tuple(cameras)
    if not cameras or not all(isinstance(c, str) and c for c in cameras):
        raise ValueError(f"cameras: expected a non-empty sequence of camera names, got {cameras!r}")
    if isinstance(num_frames, bool) or not isinstance(num_frames, int) or num_frames < 1:
        raise ValueError(f"num_frames: expected an int >= 1, got {num_frames!r}")
    src = [(*in_prefix, c) for c in cameras]
    dst = [(*out_prefix, c) for c in cameras]
    return Compose(UnsqueezeTransform(dim=-4, in_keys=src, out_keys=dst),
                   StridedCatFrames(num_frames, check_stride(stride, "stride"), dim=-4, in_keys=dst,
                                    out_keys=dst, padding="same"))


class PactWAMPolicy(TensorDictSequential):
    """History encoder -> joint flow sampler -> codec decoder (see the module docstring).

    Key contract (``B`` decisions):
        reads  ``("history", "image", cam)`` uint8 ``[B, N, 3, S, S]`` for each camera, and
               ``"language_instruction"``;
        writes ``("context", "hidden" | "mask")``, ``("vla_action", "chunk")`` float32
               ``[B, T, d_a]`` (physical units), and for the joint variant
               ``("forecast", "latents", cam)`` ``[B, T, K, d_v]`` and ``("forecast", "image", cam)``
               float32 ``[B, T, 3, S, S]`` in [0, 1].

    Args:
        history_encoder: a ``HistoryEncoder``.
        sampler: a ``JointFlowSampler`` over the same cameras, whose flow's context width equals
            the encoder's.
        codec: the codec whose latents the flow forecasts; decodes the previews (joint variant).
            ``None`` (or a non-joint variant) writes no previews.
        bf16: run the networks under CPU/CUDA bf16 autocast (outputs stay float32): ``True`` /
            ``False`` force it, ``"auto"`` (or ``None``) turns it on where the device computes bf16
            natively (``pact_rl.precision.resolve_bf16``, on the device the modules are on now); a
            resolved ``Bf16Choice`` is kept as it is. ``policy.precision`` holds the choice and
            why, ``policy.bf16`` the bool.
        metadata: free-form provenance kept on the policy (e.g. the checkpoint's ``policy.json``).

    The forward runs without gradients: the actor is for execution; training uses the modules
    and ``FlowMatchingLoss`` directly.
    """

    def __init__(self, history_encoder: HistoryEncoder, sampler: JointFlowSampler,
                 codec: TiTokVAE | None = None, *, bf16: bool | str | None | Bf16Choice = False,
                 metadata: dict | None = None):
        if not isinstance(history_encoder, HistoryEncoder):
            raise TypeError(f"history_encoder: expected a HistoryEncoder, got {type(history_encoder).__name__}")
        if not isinstance(sampler, JointFlowSampler):
            raise TypeError(f"sampler: expected a JointFlowSampler, got {type(sampler).__name__}")
        cams = tuple(history_encoder.config.cameras)
        if sampler.flow.config.has_visual and tuple(sampler.cameras) != cams:
            raise ValueError(f"sampler.cameras: expected the history encoder's cameras {list(cams)}, "
                             f"got {list(sampler.cameras)}")
        flow_cfg = sampler.flow.config
        if flow_cfg.context_dim != history_encoder.context_dim:
            raise ValueError(f"sampler: the flow's context_dim is {flow_cfg.context_dim}, the history "
                             f"encoder's context width is {history_encoder.context_dim}")
        modules = [history_encoder, sampler]
        joint = flow_cfg.variant == "joint"
        if joint and codec is not None:
            if not isinstance(codec, TiTokVAE):
                raise TypeError(f"codec: expected a TiTokVAE, got {type(codec).__name__}")
            if (codec.config.latent_tokens, codec.config.latent_dim) != (flow_cfg.latent_tokens, flow_cfg.latent_dim):
                raise ValueError(f"codec: latents are [{codec.config.latent_tokens}, {codec.config.latent_dim}], "
                                 f"the flow forecasts [{flow_cfg.latent_tokens}, {flow_cfg.latent_dim}]")
            modules.append(CodecDecoder(codec, cams, in_prefix=("forecast", "latents"),
                                        out_prefix=("forecast", "image")))
        super().__init__(*modules)
        self.cameras = cams
        self.bf16 = bf16
        self.metadata = dict(metadata or {})
        self.decodes_previews = joint and codec is not None
        self.previews = True

    @property
    def previews(self) -> bool:
        """Whether the forward decodes the previews ``("forecast", "image", cam)`` (where there is a
        codec). ``False`` skips the decoder: the chunk and the forecast latents are the same, nothing
        else is drawn (the decoder is deterministic). ``pact_rl.collectors.evaluate`` turns it off where
        nobody reads them (the fixed-prefix protocols without recordings)."""
        return self._previews

    @previews.setter
    def previews(self, value) -> None:
        if not isinstance(value, bool):
            raise TypeError(f"previews: expected a bool, got {type(value).__name__} {value!r}")
        self._previews = value

    @property
    def sampler(self) -> JointFlowSampler:
        """The joint flow sampler (its ``steps`` and ``temperature`` τ can be set in place)."""
        return self.module[1]

    @property
    def bf16(self) -> bool:
        """Whether the forward runs under bf16 autocast (``self.precision.enabled``)."""
        return self.precision.enabled

    @bf16.setter
    def bf16(self, value) -> None:  # resolved on the device the modules are on now
        device = next(self.parameters(), torch.empty(0)).device
        self.precision = resolve_bf16(value, device)

    @property
    def history_encoder(self) -> HistoryEncoder:
        return self.module[0]

    @property
    def sampler(self) -> JointFlowSampler:
        return self.module[1]

    @property
    def num_frames(self) -> int:
        """N, the history frames the env's ``history_transform`` must keep."""
        return self.history_encoder.config.num_frames

    @property
    def horizon(self) -> int:
        return self.sampler.flow.config.horizon

    @property
    def action_dim(self) -> int:
        return self.sampler.flow.config.action_dim

    previews_source = "decoded"  # its previews are the codec's decoding of forecast latents

    @property
    def action_stride(self) -> int:
        """S, env steps per policy step, from the checkpoint (1 for checkpoints from before it
        was recorded: they were trained at the env rate)."""
        return check_stride(self.metadata.get("action_stride", 1))

    @property
    def history_spec(self) -> tuple[tuple[str, ...], int, int]:
        """``(cameras, N, S)``: what the env's history buffer must hold (used by
        ``pact_rl.collectors.evaluate`` to add :func:`history_transform` to every env worker)."""
        return self.cameras, self.num_frames, self.action_stride

    def history_transform(self) -> Compose:
        """The env transform this policy reads its history from."""
        return history_transform(self.cameras, self.num_frames, stride=self.action_stride)

    def env_transform(self) -> Compose:
        """What :meth:`env_actor` needs on the env: ``InitTracker()`` (``"is_init"``, when to plan),
        :class:`~pact_rl.envs.commands.LastCommand` (``("observation", "last_command")``, where the
        interpolation starts; the start pose at reset) and :meth:`history_transform`.

        Put it on the batched env, ``TransformedEnv(SerialEnv(n, make), policy.env_transform())``
        (``ParallelEnv`` alike): the actor's cache then stays in the rollout's TensorDict."""
        if self.action_dim not in ACTION_MODE_OF_DIM:
            raise ValueError(f"action_dim: env_transform knows the env actions {ACTION_MODE_OF_DIM} (dim: mode), "
                             f"the policy outputs {self.action_dim}-D actions")
        mode = ACTION_MODE_OF_DIM[self.action_dim]
        return Compose(InitTracker(), LastCommand(self.action_dim, init_key=initial_command_key(mode)),
                       *self.history_transform().transforms)

    def env_actor(self, protocol: str = "full") -> MultiStepActorWrapper:
        """This policy as a TorchRL actor that emits one env-rate command per env step.

        ``MultiStepActorWrapper(TensorDictSequential(policy, EnvRateCommands(S)), n_steps=16·S,
        replan_interval=h·S, chunk_keys=[("vla_action", "env_chunk")], action_keys=["action"])``:
        at each decision the policy's 16 commands are expanded to 16·S env commands, linearly from
        the last executed command (:func:`pact_rl.envs.commands.expand_commands`, what
        ``pact_rl.collectors``' executors run), and ``"action"`` is the current step's.

        Args:
            protocol: ``"full"`` (all 16 policy steps of a chunk, then replan), ``"fixed12"`` or
                ``"fixed6"`` (replan after 12 or 6 policy steps). Proposal Review needs a reviewer:
                ``pact_rl.collectors.make_executor(policy, "pr", reviewer=..., action_dim=...)``.

        The env needs :meth:`env_transform` and a batch dimension (``SerialEnv(1, ...)`` for one
        env). Keys: reads the policy's in_keys, ``("observation", "last_command")`` and
        ``"is_init"``; writes ``"action"`` ``[B, d_a]``, the cache ``("vla_action", "env_chunk")``
        ``[B, 16·S, d_a]`` (with the decision's ``("vla_action", "chunk")``) and ``"counter"``.

        Examples:
            >>> from torchrl.envs import SerialEnv, TransformedEnv
            >>> from pact_rl.envs import make_env
            >>> policy = load_policy("tiny-transfer-cube")
            >>> env = TransformedEnv(SerialEnv(1, lambda: make_env("transfer_cube", cameras=("top",))),
            ...                      policy.env_transform())
            >>> td = env.rollout(3, policy.env_actor("full"))   # one decision: 16 commands, 64 env steps
            >>> td["action"].shape, td["vla_action", "env_chunk"].shape
            (torch.Size([1, 3, 14]), torch.Size([1, 3, 64, 14]))
        """
        if protocol not in FIXED_PREFIX:
            hint = (" (Proposal Review needs a reviewer: pact_rl.collectors.make_executor(policy, 'pr', "
                    "reviewer=..., action_dim=...))" if protocol == "pr" else "")
            raise ValueError(f"protocol: expected one of {list(FIXED_PREFIX)}, got {protocol!r}{hint}")
        prefix = FIXED_PREFIX[protocol]
        if prefix > self.horizon:
            raise ValueError(f"protocol: {protocol!r} executes {prefix} policy steps, the policy's chunk holds "
                             f"{self.horizon}")
        stride = self.action_stride
        return MultiStepActorWrapper(TensorDictSequential(self, EnvRateCommands(stride)), self.horizon * stride,
                                     replan_interval=prefix * stride, chunk_keys=[ENV_CHUNK_KEY],
                                     action_keys=["action"])

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        device = next(self.parameters()).device.type
        with torch.autocast(device, dtype=torch.bfloat16, enabled=self.bf16):
            if self.decodes_previews and not self.previews:  # encoder and sampler only
                return self.sampler(self.history_encoder(tensordict))
            return super().forward(tensordict, *args, **kwargs)


# ------------------------------------------------------------------------------------ checkpoints
def save_policy(path: str | os.PathLike, *, history_encoder: HistoryEncoder, flow, codec: TiTokVAE,
                action_normalizer: Normalizer, latent_normalizers: dict[str, Normalizer],
                action_stride: int = 1, extra: dict | None = None) -> Path:
    """Write a policy checkpoint directory (layout in the module docstring) atomically: built
    under ``<path>.partial`` and renamed."""
    import shutil

    from pact_rl.modules.codec import save_codec
    from pact_rl.modules.flow import flow_fingerprint, save_flow
    from pact_rl.modules.history import save_history_encoder

    final = Path(path)
    partial = final.with_name(final.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    (partial / "normalizers").mkdir(parents=True)
    save_history_encoder(partial / "history", history_encoder)
    save_flow(partial / "flow", flow)
    save_codec(partial / "codec", codec)
    action_normalizer.save(partial / "normalizers" / "action.json")
    for cam, n in latent_normalizers.items():
        n.save(partial / "normalizers" / f"latents.{cam}.json")
    meta = {"format": POLICY_FORMAT, "cameras": list(history_encoder.config.cameras),
            "allocation": history_encoder.config.allocation, "variant": flow.config.variant,
            "action_dim": flow.config.action_dim, "horizon": flow.config.horizon,
            "action_stride": check_stride(action_stride),
            "codec_fingerprint": codec_fingerprint(codec), "flow_fingerprint": flow_fingerprint(flow),
            **(extra or {})}
    (partial / "policy.json").write_text(json.dumps(meta, indent=2) + "\n")
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial, final)
    return final


def load_policy(path: str | os.PathLike, *, steps: int = 10, bf16: bool | str | None | Bf16Choice = False,
                generator: torch.Generator | None = None, map_location: str | torch.device = "cpu",
                reuse_context_kv: bool = True) -> PactWAMPolicy:
    """A :class:`PactWAMPolicy` from a checkpoint directory written by ``recipes/train_wam.py``, a
    shipped checkpoint's name (``pact_rl.pretrained.list()``) or its folder.

    An existing path wins over a name; anything else raises
    :class:`pact_rl.pretrained.CheckpointNotFound` (a ``FileNotFoundError``) listing the shipped
    names. Shipped folders load through :func:`pact_rl.pretrained.load` (which checks their files and
    fingerprints); a ``train_wam`` checkpoint is checked for the codec the flow was trained on (its
    fingerprint in ``policy.json``). ``bf16``: ``False`` (fp32, the default), ``True``, or ``"auto"``
    (bf16 where ``map_location`` computes it natively, ``pact_rl.precision.resolve_bf16``).

    Examples:
        >>> policy = load_policy("tiny-transfer-cube")
        >>> policy.action_stride, policy.cameras, policy.action_dim
        (4, ('top',), 14)
    """
    from pact_rl import pretrained

    try:
        root = pretrained.resolve(path)
    except pretrained.CheckpointNotFound as e:
        raise pretrained.CheckpointNotFound(f"load_policy: {e}") from None
    if pretrained.is_shipped(root):
        return pretrained.load(root, steps=steps, bf16=bf16, generator=generator, map_location=map_location,
                               reuse_context_kv=reuse_context_kv)
    meta_path = root / "policy.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"load_policy: {meta_path} not found; expected a checkpoint directory "
                                "written by recipes/train_wam.py")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != POLICY_FORMAT:
        raise ValueError(f"load_policy: {meta_path} has format {meta.get('format')!r}, expected {POLICY_FORMAT!r}")
    codec = load_codec(root / "codec", map_location=map_location)
    if codec_fingerprint(codec) != meta["codec_fingerprint"]:
        raise ValueError(f"load_policy: the codec in {root} has fingerprint {codec_fingerprint(codec)}, "
                         f"the policy was trained on latents of codec {meta['codec_fingerprint']}")
    encoder = load_history_encoder(root / "history", map_location=map_location)
    flow = load_flow(root / "flow", map_location=map_location)
    return assemble_policy(meta, encoder, flow, codec, root / "normalizers", steps=steps, bf16=bf16,
                           generator=generator, map_location=map_location, reuse_context_kv=reuse_context_kv)


def assemble_policy(meta: dict, encoder: HistoryEncoder, flow, codec: TiTokVAE | None, normalizers: Path, *,
                    steps: int = 10, bf16: bool | str | None | Bf16Choice = False,
                    generator: torch.Generator | None = None, map_location: str | torch.device = "cpu",
                    reuse_context_kv: bool = True) -> PactWAMPolicy:
    """The sampler and policy over loaded modules and the ``normalizers/`` directory of a checkpoint
    (shared by :func:`load_policy` and ``pact_rl.pretrained.load``)."""
    precision = resolve_bf16(bf16, map_location)  # for the device the policy will run on
    cams = tuple(meta["cameras"])
    action_norm = Normalizer.load(normalizers / "action.json")
    latent_norms = {c: Normalizer.load(normalizers / f"latents.{c}.json") for c in cams}
    # visual_auxiliary / action_only models generate actions only at inference
    sampler = JointFlowSampler(flow, cameras=cams if flow.config.has_visual else None, action_normalizer=action_norm,
                               latent_normalizer=latent_norms if flow.config.variant == "joint" else None,
                               steps=steps, reuse_context_kv=reuse_context_kv, generator=generator)
    policy = PactWAMPolicy(encoder, sampler, codec, bf16=precision, metadata=meta)
    return policy.to(map_location).eval()


def policy_proposer(task: str, *, checkpoint: Annotated[str, Option(example="tiny-transfer-cube")],
                    cameras=("top",), image_size: int = 96, action_mode: str = "joint", seed: int = 0,
                    steps: int = 10, bf16: Annotated[bool | str | None, Option(parse=bf16_setting)] = "auto",
                    temperature: float = 1.0, previews: bool = True,
                    variant: str = "clean", instructions: str = "train", max_steps: int | None = None) -> PactWAMPolicy:
    """Proposer factory of a trained policy for ``pact_rl.collectors.evaluate`` (registered there as
    ``"policy"``; options ``checkpoint``, ``steps``, ``bf16``, ``temperature`` (the sampler's τ: starting
    noise ``N(0, τ²)``, default 1; recorded with the run's ``proposer_options``), ``previews`` (decode the
    previews, :attr:`PactWAMPolicy.previews`; the evaluation passes ``False`` where nobody reads them);
    ``variant``, ``instructions`` and
    ``max_steps`` are the env configuration every proposer is given, unused here). Its signature is
    what ``--proposer-option`` is checked against (:mod:`pact_rl.options`).

    ``bf16``: ``"auto"`` (the default: bf16 autocast only where the CPU or GPU computes it
    natively), ``"true"`` / ``"false"`` (or JSON ``true`` / ``false``) force it; the choice and why
    are ``policy.precision`` (``eval_info.json``'s ``"precision"``).

    ``checkpoint`` is a checkpoint directory written by ``recipes/train_wam.py``, a shipped folder, or
    the name of a shipped checkpoint (``pact_rl.pretrained.list()``); an existing path wins over a name.
    The policy's ``history_transform()`` must run on the env (the evaluation adds it to every worker);
    checks that the evaluated cameras, image size and action mode fit the checkpoint."""
    from pact_rl import pretrained

    precision = resolve_bf16(bf16, "cpu", field="proposer option bf16")  # a bad value fails before loading
    temperature = check_temperature(temperature, "proposer option temperature")
    gen = torch.Generator().manual_seed(int(seed))
    root = pretrained.resolve(checkpoint)
    load = pretrained.load if pretrained.is_shipped(root) else load_policy
    policy = load(root, steps=steps, bf16=precision, generator=gen)
    policy.sampler.temperature = temperature
    policy.previews = previews
    missing = [c for c in policy.cameras if c not in tuple(cameras)]
    if missing:
        raise ValueError(f"cameras: the policy at {checkpoint} reads cameras {list(policy.cameras)}; the "
                         f"evaluation renders {list(cameras)} (missing {missing})")
    size = policy.history_encoder.config.image_size
    if size != image_size:
        raise ValueError(f"image_size: the policy at {checkpoint} takes {size} px images, the evaluation renders {image_size}")
    expected = {"joint": 14, "ee": 16}[action_mode]
    if policy.action_dim != expected:
        raise ValueError(f"action_mode: the policy at {checkpoint} outputs {policy.action_dim}-D actions, "
                         f"action_mode {action_mode!r} expects {expected}")
    return policy
