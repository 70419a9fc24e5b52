"""Training windows over recorded episodes: which frames a window holds, and a batch sampler.

Window semantics (paper, "Data Construction", with a policy time step). A window is anchored at its
*current frame* ``t`` of episode ``e`` (length ``T``); with ``S = spec.stride`` (the policy's
``action_stride``: env steps per policy step) and ``H = spec.horizon`` it holds

* history: ``N = spec.history`` observations at frames ``t-(N-1)*S, ..., t-S, t``; frames before
  the episode start repeat frame 0 and are flagged (``("history", "pad")``);
* targets: pair ``j = 0..H-1`` is the observation ``O_{t+S(j+1)}`` and the action that leads to it,
  the command at the *end* of its ``S``-step interval, ``a_{t+S(j+1)-1}`` (for ``S = 1`` these are
  the paper's ``a_t .. a_{t+H-1}`` and ``O_{t+1} .. O_{t+H}``).

Every recorded frame is a current frame (``t = 0 .. T-1``): targets past the episode's end repeat
its last action and frame (the robot holds its final pose) and are flagged in ``action_is_pad``
(LeRobot's name) ``[H]``: true where ``O_{t+S(j+1)}`` lies past the last recorded frame ``T-1``.
A training loss either masks those pairs or learns the hold (``loss.mask_padding`` of
``recipes/train_wam.py``). Episodes of length 0 have no window and are reported, never dropped
silently.

DAgger targets (``action_targets="plan"``, ``data.dagger_targets`` of ``recipes/train_wam.py``). A
DAgger rollout's ``action`` at frame ``u`` is the expert's label at the state the *policy* reached
there, so the default targets of a window at ``t`` (``"visited"``) are one label per pair, each
re-planned from another state of the policy's path. Rollouts written with the expert's own plan
(``collect_dagger(plan=True)``: the LeRobot feature :data:`PLAN_FEATURE`, ``[H_p, A]`` per frame, at
the policy stride recorded with it, :func:`plan_layout`) give instead, with ``"plan"``, the target
actions of the windows of their episodes from the plan stored at frame ``t``: pair ``j``'s
``a_{t+S(j+1)-1}`` is row ``j`` of it, the command the expert would have given then had it acted
from frame ``t``'s state on (its open-loop chunk). The plan's stride must be the windows' (and its
``H_p >= H``; :func:`check_plan` refuses others). Everything else of such a window — its history,
its target observations, ``action_is_pad`` (past the episode's end the plan's rows are kept: they
are still the expert's plan) — is as with ``"visited"``, and episodes without the plan (e.g.
demonstrations, whose labels are the expert's own commands already) keep their per-frame targets.

Data comes from a ``FrameSource`` (per-frame entries of one episode at given frames).
``DecodedFrameSource`` decodes a LeRobot dataset's videos; a memory-mapped feature cache
implements the same protocol elsewhere; ``ConcatFrameSource`` serves several sources (e.g.
several datasets) as one, under global episode ids. ``WindowSampler`` turns a source into
shuffled, seeded batches of windows.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase

LANGUAGE_KEY = "language_instruction"
# the expert's open-loop plan from each frame of a DAgger rollout (``collect_dagger(plan=True)``):
# the LeRobot feature [H_p, A] (its "info": {"action_stride", "horizon"}) and its TensorDict key
PLAN_FEATURE = "plan.action"
PLAN_KEY = ("plan", "action")
ACTION_TARGETS = ("visited", "plan")  # where a window's target actions come from (module docstring)


# --------------------------------------------------------------------------------- spec
@dataclass(frozen=True)
class WindowSpec:
    """Shape of a training window.

    Args:
        history: number of observations in the history, current frame included (``N >= 1``).
        stride: env steps per policy step (``S >= 1``): frames between consecutive history
            observations and between consecutive targets (the policy's ``action_stride``).
        horizon: number of target actions and of target future observations (``H >= 1``).
    """

    history: int = 16
    stride: int = 1
    horizon: int = 16

    def __post_init__(self):
        for name in ("history", "stride", "horizon"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"WindowSpec.{name} must be an int >= 1, got {value!r}")

    def history_frames(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frames of the history of windows at current frames ``t`` [n]: (frames, pad), both
        [n, N]; ``frames`` is clipped at 0 and ``pad`` marks the entries that were clipped."""
        raw = np.asarray(t, dtype=np.int64)[:, None] + self.stride * np.arange(-(self.history - 1), 1)
        return np.maximum(raw, 0), raw < 0

    def target_frames(self, t: np.ndarray) -> np.ndarray:
        """Frames of the target observations ``O_{t+S(j+1)}``, j = 0..H-1 [n, H], unclipped; the
        target actions are at these frames minus one."""
        return np.asarray(t, dtype=np.int64)[:, None] + self.stride * np.arange(1, self.horizon + 1)

    @property
    def span(self) -> int:
        """Env steps a full chunk of ``H`` policy steps covers (``S * H``)."""
        return self.stride * self.horizon


# --------------------------------------------------------------------------------- index
@dataclass(frozen=True)
class WindowIndex:
    """Every window of a set of episodes.

    Args:
        pairs: int64 [n, 2] of (episode, t), sorted by episode then t.
        skipped_episodes: episodes without any frame (length 0), sorted.
    """

    pairs: np.ndarray
    skipped_episodes: list[int]

    def __len__(self) -> int:
        return len(self.pairs)


def window_index(lengths: Sequence[int] | Mapping[int, int], spec: WindowSpec | None = None) -> WindowIndex:
    """All windows of episodes with the given lengths: every frame ``t = 0 .. T-1`` of every episode.

    Args:
        lengths: episode lengths, as a list (episode ``i`` has ``lengths[i]`` frames) or a dict
            ``{episode: length}`` (e.g. one split's episodes).
        spec: the window shape (kept for the call's symmetry with the sampler; every frame is a
            current frame whatever the shape, targets past the end are padded).

    Returns:
        a ``WindowIndex``. Empty episodes are listed in ``skipped_episodes`` and announced with a
        ``UserWarning``.
    """
    items = sorted(lengths.items() if isinstance(lengths, Mapping) else enumerate(lengths))
    pairs, skipped = [], []
    for episode, length in items:
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 0:
            raise ValueError(f"episode {episode}: length must be an int >= 0, got {length!r}")
        n = int(length)
        if n == 0:
            skipped.append(int(episode))
            continue
        pairs.append(np.stack([np.full(n, episode, dtype=np.int64), np.arange(n, dtype=np.int64)], 1))
    if skipped:
        warnings.warn(f"{len(skipped)} of {len(items)} episodes have no frames and give no windows: "
                      + ", ".join(str(e) for e in skipped), stacklevel=2)
    return WindowIndex(pairs=np.concatenate(pairs) if pairs else np.zeros((0, 2), dtype=np.int64),
                       skipped_episodes=skipped)


# --------------------------------------------------------------------------------- plans
def plan_layout(dataset) -> dict | None:
    """``{"action_stride": S, "horizon": H_p}`` of a dataset's :data:`PLAN_FEATURE` (an opened
    ``LeRobotDataset``), ``None`` when it has none; ``DatasetFormatError`` for a malformed one."""
    from pact_rl.data.lerobot import DatasetFormatError

    feature = dataset.features.get(PLAN_FEATURE)
    if feature is None:
        return None
    shape = list(feature.get("shape") or [])
    stride = (feature.get("info") or {}).get("action_stride")
    if len(shape) != 2 or isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise DatasetFormatError(f"{dataset.root}: feature {PLAN_FEATURE!r} must have shape [horizon, action dim] "
                                 f"and info.action_stride >= 1, got shape {shape}, info {feature.get('info')!r}")
    return {"action_stride": int(stride), "horizon": int(shape[0])}


def check_plan(dataset, spec: WindowSpec, where: str | None = None) -> dict | None:
    """:func:`plan_layout` of ``dataset`` after checking that windows of ``spec`` can take their target
    actions from it: the plan's ``action_stride`` is ``spec.stride`` (the policy stride its rows are
    spaced by) and its horizon at least ``spec.horizon``; otherwise ``ValueError`` naming both
    (``where``: how the caller names the dataset). ``None`` for a dataset without a plan."""
    layout = plan_layout(dataset)
    if layout is None:
        return None
    where = f"{where}: " if where else ""
    if layout["action_stride"] != spec.stride:
        raise ValueError(f"{where}the expert's plans in {dataset.root} ({PLAN_FEATURE}) are at action stride "
                         f"{layout['action_stride']} (that of the policy whose rollouts they label), the training "
                         f"windows' stride (model.action_stride) is {spec.stride}: train at action stride "
                         f"{layout['action_stride']}, or take the per-frame labels (dagger targets 'visited')")
    if layout["horizon"] < spec.horizon:
        raise ValueError(f"{where}the expert's plans in {dataset.root} ({PLAN_FEATURE}) hold {layout['horizon']} "
                         f"commands per frame, the training windows need {spec.horizon} (their horizon)")
    return layout


def _plan_selection(dataset, plan: WindowSpec | None, where: str) -> list[str]:
    """The keys a source serving ``dataset`` selects for the plans: ``["plan"]`` when ``plan`` is a
    spec and the dataset has a plan (checked against it, :func:`check_plan`), else none."""
    if plan is None:
        return []
    if not isinstance(plan, WindowSpec):
        raise TypeError(f"{where}: plan must be the WindowSpec of the windows or None, got {type(plan).__name__}")
    return [PLAN_KEY[0]] if check_plan(dataset, plan) is not None else []


# --------------------------------------------------------------------------------- sources
@runtime_checkable
class FrameSource(Protocol):
    """Per-frame data of episodes.

    ``lengths``: ``{episode: number of frames}`` of every episode the source serves.
    ``gather(episode, frames)``: a TensorDict ``[len(frames)]`` of that episode's entries at
    ``frames`` (int64 [n], any order, repeats allowed): ``"action"`` [n, A], observation entries
    under ``"observation"`` (e.g. ``("observation", "state")`` [n, S], ``("observation", "image",
    cam)`` uint8 [n, 3, H, W], or latents), and optionally ``"language_instruction"`` (strings).
    """

    lengths: dict[int, int]

    def gather(self, episode: int, frames: np.ndarray) -> TensorDictBase: ...


def check_frames(lengths: dict[int, int], episode: int, frames) -> np.ndarray:
    """``frames`` as int64, after checking that a source serving ``lengths`` has them."""
    if episode not in lengths:
        raise KeyError(f"episode {episode} is not served by this source (episodes {sorted(lengths)})")
    frames = np.asarray(frames, dtype=np.int64)
    length = lengths[episode]
    if frames.size and (frames.min() < 0 or frames.max() >= length):
        raise IndexError(f"episode {episode} has frames 0..{length - 1}, asked for frames "
                         f"{frames.min()}..{frames.max()}")
    return frames


class DecodedFrameSource:
    """A ``FrameSource`` over a LeRobot dataset that decodes whole episodes.

    Each needed episode is read and its videos decoded once, then kept in an LRU cache of at most
    ``cache_size`` episodes (decoded frames are large: T x cameras x 3 x H x W bytes each).
    Shuffled sampling over many more episodes than the cache holds decodes an episode for almost
    every window; it is the reference source, the feature cache is the fast one.

    Args:
        dataset: an opened ``LeRobotDataset`` (``pact_rl.data.lerobot.open_dataset``).
        episodes: the episodes to serve (default: all).
        cache_size: most decoded episodes kept in memory (``>= 1``).
        decode_video: decode the videos; without, the entries hold no images (cheap, e.g. for
            fitting an action normalizer).
        plan: the ``WindowSpec`` of the windows that take their target actions from the
            dataset's expert plans (``action_targets="plan"``): where the dataset has them
            (:data:`PLAN_FEATURE`, checked by :func:`check_plan`) the entries include
            :data:`PLAN_KEY` [H_p, A] per frame. ``None`` (default): no plan entries.

    Entries: ``"action"``, everything under ``"observation"`` (``("observation", "state")``,
    ``("observation", "image", cam)`` uint8 [3, H, W] per frame) and ``"language_instruction"``.
    """

    def __init__(self, dataset, episodes: Sequence[int] | None = None, *, cache_size: int = 4,
                 decode_video: bool = True, plan: WindowSpec | None = None):
        if isinstance(cache_size, bool) or not isinstance(cache_size, int) or cache_size < 1:
            raise ValueError(f"cache_size must be an int >= 1, got {cache_size!r}")
        episodes = range(dataset.num_episodes) if episodes is None else episodes
        bad = [e for e in episodes if not 0 <= int(e) < dataset.num_episodes]
        if bad:
            raise ValueError(f"episodes {bad} are not in the dataset at {dataset.root}, which has "
                             f"episodes 0..{dataset.num_episodes - 1}")
        self.dataset = dataset
        self.lengths = {int(e): int(dataset.episodes[int(e)]["length"]) for e in episodes}
        self.cache_size = cache_size
        self.decode_video = decode_video
        self._plan_keys = _plan_selection(dataset, plan, "DecodedFrameSource")
        self.has_plan = bool(self._plan_keys)
        self._cache: OrderedDict[int, TensorDictBase] = OrderedDict()

    def _episode(self, episode: int) -> TensorDictBase:
        if episode in self._cache:
            self._cache.move_to_end(episode)
            return self._cache[episode]
        td = self.dataset.episode(episode, decode_video=self.decode_video)
        td = td.select("action", "observation", *self._plan_keys,
                       *([LANGUAGE_KEY] if LANGUAGE_KEY in td.keys() else []))
        self._cache[episode] = td
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return td

    def gather(self, episode: int, frames: np.ndarray) -> TensorDictBase:
        """Entries of ``episode`` at ``frames`` (int64 [n]): a TensorDict [n]."""
        frames = check_frames(self.lengths, episode, frames)
        return self._episode(episode)[torch.from_numpy(frames)]


class ConcatFrameSource:
    """A ``FrameSource`` serving several sources as one, under global episode ids.

    Source ``i``'s local episode ``e`` is global episode ``offsets[i] + e``, where ``offsets[i]``
    is the sum over the earlier sources of (their largest local episode id + 1); a source serving
    no episode adds nothing. The first source's ids are therefore unchanged, and every global id
    maps back to one (source, local episode).

    Args:
        sources: the ``FrameSource`` s, in order (at least one); their local episode ids must be
            ints ``>= 0``.

    Attributes:
        lengths: ``{global episode: number of frames}`` of every episode of every source.
        offsets: the global id of each source's local episode 0.

    Examples:
        >>> from tensordict import TensorDict
        >>> class Toy:  # a FrameSource of ``n`` episodes of 5 frames
        ...     def __init__(self, n, value):
        ...         self.lengths, self.value = {e: 5 for e in range(n)}, value
        ...     def gather(self, episode, frames):
        ...         return TensorDict({"action": torch.full((len(frames), 1), float(self.value))}, [len(frames)])
        >>> src = ConcatFrameSource([Toy(10, 0), Toy(5, 1)])   # 10 + 5 episodes
        >>> src.offsets, len(src.lengths), src.locate(12)       # global 12 = the second's episode 2
        ([0, 10], 15, (1, 2))
        >>> src.gather(12, np.arange(2)).get("action").flatten().tolist()
        [1.0, 1.0]
    """

    def __init__(self, sources: Sequence[FrameSource]):
        sources = list(sources)
        if not sources:
            raise ValueError("ConcatFrameSource needs at least one source")
        for i, s in enumerate(sources):
            if not isinstance(s, FrameSource):
                raise TypeError(f"sources[{i}]: expected a FrameSource (a 'lengths' dict and a 'gather' "
                                f"method), got {type(s).__name__}")
        self.sources = sources
        self.offsets: list[int] = []
        self.lengths: dict[int, int] = {}
        self._where: dict[int, tuple[int, int]] = {}
        offset = 0
        for i, s in enumerate(sources):
            bad = [e for e in s.lengths if isinstance(e, bool) or not isinstance(e, (int, np.integer)) or e < 0]
            if bad:
                raise ValueError(f"sources[{i}]: episode ids must be ints >= 0, got {bad}")
            self.offsets.append(offset)
            for e, n in sorted(s.lengths.items()):
                self.lengths[offset + int(e)] = int(n)
                self._where[offset + int(e)] = (i, int(e))
            offset += max(int(e) for e in s.lengths) + 1 if s.lengths else 0

    def global_episodes(self, source: int, episodes: Sequence[int] | None = None) -> list[int]:
        """The global ids of ``episodes`` (local ids; default: every one it serves) of ``sources[source]``."""
        local = sorted(self.sources[source].lengths) if episodes is None else episodes
        return [self.offsets[source] + int(e) for e in local]

    def locate(self, episode: int) -> tuple[int, int]:
        """``(source index, local episode)`` of global ``episode``; ``KeyError`` if none serves it."""
        try:
            return self._where[int(episode)]
        except KeyError:
            raise KeyError(f"episode {episode} is not served by this source (episodes "
                           f"{sorted(self.lengths)})") from None

    def gather(self, episode: int, frames: np.ndarray) -> TensorDictBase:
        """Entries of global ``episode`` at ``frames``: its source's ``gather`` of the local episode."""
        i, local = self.locate(episode)
        return self.sources[i].gather(local, frames)


# --------------------------------------------------------------------------------- sampler
class WindowSampler:
    """Batches of windows from a ``FrameSource``; each ``iter()`` is one epoch.

    Each batch is a TensorDict [B] with

    * ``("history", k)`` [B, N, ...] for every per-frame entry ``k`` of the source (``"action"``,
      ``("observation", ...)``); ``("history", "frame")`` int64 [B, N] the frames used (padding
      repeats frame 0) and ``("history", "pad")`` bool [B, N] true where the window reached before
      frame 0. Note that the history's last action is ``a_t``, the first target action for
      ``S = 1``: a model conditioned on history actions must not read it;
    * ``("target", "action")`` [B, H, A] the actions ``a_{t+S(j+1)-1}``, and
      ``("target", "observation", ...)`` [B, H, ...] the observations ``O_{t+S(j+1)}``;
      ``("target", "frame")`` int64 [B, H] the observation frames and ``("target",
      "action_frame")`` int64 [B, H] the action frames, both clipped to the last frame ``T-1``;
    * ``"action_is_pad"`` bool [B, H]: true where the pair lies past the episode's end (its
      targets repeat the last frame and action);
    * ``"episode"`` int64 [B], ``"frame"`` int64 [B] (the current frame ``t``), and
      ``"language_instruction"`` [B] (at frame ``t``) when the source provides it;
    * with ``action_targets="plan"`` only: ``"action_from_plan"`` bool [B], true where the window's
      target actions are the expert's plan stored at frame ``t`` (module docstring).

    Entries of the source under ``"plan"`` (:data:`PLAN_KEY`) never appear in the history; with
    ``"visited"`` they are ignored, so a batch is the same whether the source serves them or not.

    Order: with ``shuffle``, epoch ``k`` (the ``k``-th ``iter()`` call, counting from 0, or the
    value given to ``set_epoch``) visits the windows in the order of
    ``numpy.random.default_rng([seed, k]).permutation(num_windows)``: the same seed gives the same
    batches, and every epoch is reshuffled. Without ``shuffle`` the order is by episode, then t.

    Args:
        source: a ``FrameSource``.
        spec: the window shape.
        batch_size: windows per batch.
        seed: seed of the shuffle.
        shuffle: shuffle the windows each epoch.
        drop_last: drop the last batch when it is smaller than ``batch_size``.
        episodes: restrict to these episodes of the source (e.g. one split's); default all.
        action_targets: ``"visited"`` (default: pair ``j``'s action is the per-frame ``"action"``
            at frame ``t+S(j+1)-1``) or ``"plan"`` (in episodes whose source serves
            :data:`PLAN_KEY` — build the sources with ``plan=spec`` — the first ``H`` rows of the
            plan at frame ``t``; elsewhere as ``"visited"``).
    """

    def __init__(self, source: FrameSource, spec: WindowSpec, *, batch_size: int, seed: int = 0,
                 shuffle: bool = True, drop_last: bool = False,
                 episodes: Sequence[int] | None = None, action_targets: str = "visited"):
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {seed!r}")
        if action_targets not in ACTION_TARGETS:
            raise ValueError(f"action_targets must be one of {list(ACTION_TARGETS)}, got {action_targets!r}")
        if not isinstance(source, FrameSource):
            raise TypeError(f"source must be a FrameSource (a 'lengths' dict and a 'gather' method), "
                            f"got {type(source).__name__}")
        episodes = sorted(source.lengths) if episodes is None else sorted(int(e) for e in episodes)
        missing = [e for e in episodes if e not in source.lengths]
        if missing:
            raise ValueError(f"episodes {missing} are not served by the source (it has episodes "
                             f"{sorted(source.lengths)})")
        self.source, self.spec = source, spec
        self.batch_size, self.seed, self.shuffle, self.drop_last = batch_size, int(seed), shuffle, drop_last
        self.episodes = episodes
        self.action_targets = action_targets
        self.index = window_index({e: source.lengths[e] for e in episodes}, spec)
        if len(self.index) == 0:
            raise ValueError(f"no window in episodes {episodes}: they have no frames (lengths "
                             f"{[source.lengths[e] for e in episodes]})")
        self.epoch = 0

    def __len__(self) -> int:
        n = len(self.index)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def set_epoch(self, epoch: int) -> None:
        """Make the next ``iter()`` epoch ``epoch`` (e.g. when resuming a run)."""
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[TensorDictBase]:
        n = len(self.index)
        order = (np.random.default_rng([self.seed, self.epoch]).permutation(n) if self.shuffle
                 else np.arange(n))
        self.epoch += 1
        for b in range(len(self)):
            yield self.make_batch(self.index.pairs[order[b * self.batch_size:(b + 1) * self.batch_size]])

    def make_batch(self, pairs: np.ndarray) -> TensorDictBase:
        """The batch of the windows ``pairs`` (int64 [B, 2] of (episode, t)); see the class doc."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if len(pairs) == 0:
            raise ValueError("make_batch needs at least one (episode, t) pair")
        episode, t = pairs[:, 0], pairs[:, 1]
        hist_frames, pad = self.spec.history_frames(t)      # [B, N]
        raw_targets = self.spec.target_frames(t)            # [B, H], unclipped
        last = np.array([self.source.lengths[int(e)] - 1 for e in episode], dtype=np.int64)[:, None]
        is_pad = raw_targets > last                          # past the episode's end
        target_frames = np.minimum(raw_targets, last)       # O_{t+S(j+1)}, clipped
        action_frames = np.minimum(raw_targets - 1, last)   # a_{t+S(j+1)-1}, clipped
        # one gather per episode of every frame its windows need; rows[b, j] = row of the
        # concatenated gathers holding (episode[b], frame j)
        needed = np.concatenate([hist_frames, t[:, None], target_frames, action_frames], 1)  # [B, N+1+2H]
        parts, plans, languages, rows, offset = [], [], [], np.empty_like(needed), 0
        for e in np.unique(episode):
            mask = episode == e
            frames, inverse = np.unique(needed[mask], return_inverse=True)
            td = self.source.gather(int(e), frames)
            if LANGUAGE_KEY in td.keys():
                languages.append(td.get(LANGUAGE_KEY).tolist())
                td = td.exclude(LANGUAGE_KEY)
            plan = None
            if PLAN_KEY[0] in td.keys():  # the plans are per window (at t), never history entries
                plan = td.get(PLAN_KEY, None)
                td = td.exclude(PLAN_KEY[0])
            plans.append(plan)
            parts.append(td)
            rows[mask] = offset + inverse.reshape(int(mask.sum()), -1)
            offset += len(frames)
        if languages and len(languages) != len(parts):
            raise KeyError(f"the source gives {LANGUAGE_KEY!r} for some episodes only "
                           f"({len(languages)} of {len(parts)} in this batch)")
        frames_td = torch.cat(parts) if len(parts) > 1 else parts[0]
        if "action" not in frames_td.keys():
            raise KeyError(f"the source's entries have no 'action' (keys: {list(frames_td.keys())})")
        n_hist, h = self.spec.history, self.spec.horizon
        rows = torch.from_numpy(rows)
        history = frames_td[rows[:, :n_hist]]                        # [B, N]
        current = rows[:, n_hist]                                   # [B]
        obs_rows, act_rows = rows[:, n_hist + 1:n_hist + 1 + h], rows[:, n_hist + 1 + h:]
        actions = frames_td.get("action")[act_rows]                 # [B, H, A]
        from_plan = None
        if self.action_targets == "plan":
            actions, from_plan = self._plan_actions(actions, plans, parts, current, episode)
        history.set("frame", torch.from_numpy(hist_frames))
        history.set("pad", torch.from_numpy(pad))
        target = (frames_td.select("observation")[obs_rows]           # [B, H]: O_{t+S(j+1)}
                  if "observation" in frames_td.keys() else TensorDict({}, batch_size=[len(pairs), h]))
        target.set("action", actions)                               # [B, H, A]: a_{t+S(j+1)-1}
        target.set("frame", torch.from_numpy(target_frames))
        target.set("action_frame", torch.from_numpy(action_frames))
        batch = TensorDict({"history": history, "target": target,
                            "action_is_pad": torch.from_numpy(is_pad),
                            "episode": torch.from_numpy(episode.copy()),
                            "frame": torch.from_numpy(t.copy())}, batch_size=[len(pairs)])
        if from_plan is not None:
            batch.set("action_from_plan", from_plan)
        if languages:
            flat = [s for part in languages for s in part]
            batch.set(LANGUAGE_KEY, NonTensorStack.from_list([flat[r] for r in current.tolist()]))
        return batch

    def _plan_actions(self, actions: torch.Tensor, plans: list, parts: list, current: torch.Tensor,
                      episode: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """``(actions, from_plan)``: the windows' target actions [B, H, A] with those of windows whose
        episode served plans replaced by the first ``H`` rows of the plan at their frame ``t``
        (``current``: each window's row of the concatenated gathers); ``from_plan`` bool [B]."""
        h, a = actions.shape[1], actions.shape[2]
        if all(p is None for p in plans):
            return actions, torch.zeros(len(actions), dtype=torch.bool)
        rows, has = [], []
        for e, plan, td in zip(np.unique(episode), plans, parts):
            n = td.batch_size[0]
            if plan is None:
                rows.append(torch.zeros(n, h, a, dtype=actions.dtype))
                has.append(torch.zeros(n, dtype=torch.bool))
                continue
            if plan.ndim != 3 or plan.shape[1] < h or plan.shape[2] != a:
                raise ValueError(f"episode {int(e)}: its plans {PLAN_KEY} must be [frames, >= {h}, {a}] "
                                 f"(horizon {h}, action dim {a}), got {list(plan.shape)}")
            rows.append(plan[:, :h].to(actions.dtype))
            has.append(torch.ones(n, dtype=torch.bool))
        from_plan = torch.cat(has)[current]                                      # [B]
        return torch.where(from_plan[:, None, None], torch.cat(rows)[current], actions), from_plan
