"""Rerun recording of one evaluated episode: what the robot saw, proposed, was told and did.

Entities (timeline ``step``, the env's control step; ``time`` in seconds at 50 Hz):

* ``cameras/<cam>`` — the observed frames (step 0 = reset);
* ``forecast/<cam>`` — at step t + h·S, the preview at checkpoint h (4, 8, 12, 16 policy steps;
  S = the policy's ``action_stride``, env steps per policy step) of the proposal
  the decision at t settled on (the approved one, or the last rejected one): side by side with
  ``cameras/<cam>`` it shows the forecast beside what then happened;
* ``review/attempt<i>/h<h>/<cam>`` — at the decision step, every proposal's checkpoint previews;
* ``action/executed/<name>`` — the executed (env-rate) actions; ``action/proposed/<name>`` — the
  settled proposal's 16 commands on the env steps that end their intervals, t + S(j+1) - 1
  (overwritten by the next decision);
* ``review/k`` (scalar), ``review/log`` (text: each proposal's four statuses, blocked checkpoints,
  reasons, exceptions), ``success``, ``aborted``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pact_rl.collectors.controller import CHECKPOINTS
from pact_rl.envs import constants as C


class EvalEpisodeRecorder:
    """Collects one episode's frames, actions and decisions; :meth:`write_rrd` saves them."""

    def __init__(self, *, cameras: tuple[str, ...], action_dim: int, title: str, action_stride: int = 1):
        self.cameras = tuple(cameras)
        self.action_stride = int(action_stride)
        names = C.JOINT_NAMES if action_dim == C.JOINT_ACTION_DIM else (
            C.EE_NAMES if action_dim == C.EE_ACTION_DIM else tuple(f"a{i}" for i in range(action_dim)))
        self.action_names = tuple(names)
        self.title = title
        self.frames: list[tuple[int, dict[str, np.ndarray]]] = []
        self.actions: list[tuple[int, np.ndarray]] = []
        self.decisions: list = []  # planner Decision objects (with previews)
        self.flags: list[tuple[int, bool, bool]] = []  # (step, success, aborted)

    def add_frame(self, step: int, images: dict[str, np.ndarray]) -> None:
        self.frames.append((step, {c: np.asarray(images[c]) for c in self.cameras}))

    def add_action(self, step: int, action: np.ndarray) -> None:
        self.actions.append((step, np.asarray(action, dtype=np.float64)))

    def add_decision(self, step: int, decision) -> None:
        self.decisions.append((step, decision))

    def add_flags(self, step: int, success: bool, aborted: bool) -> None:
        self.flags.append((step, bool(success), bool(aborted)))

    @staticmethod
    def _hwc(frame: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(frame).transpose(1, 2, 0))  # C×H×W → H×W×C

    def write_rrd(self, path: str | Path) -> Path:
        import rerun as rr

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        rec = rr.RecordingStream("pact_rl_eval")
        rec.save(path)

        def at(step: int):
            rec.set_time("step", sequence=step)
            rec.set_time("time", duration=step * C.CONTROL_DT)

        rec.log("episode", rr.TextDocument(self.title), static=True)
        for step, images in self.frames:
            at(step)
            for cam, frame in images.items():
                rec.log(f"cameras/{cam}", rr.Image(self._hwc(frame)))
        for step, action in self.actions:  # action a_t is executed at step t -> observation t + 1
            at(step)
            for j, name in enumerate(self.action_names):
                rec.log(f"action/executed/{name}", rr.Scalars(float(action[j])))
        for step, d in self.decisions:
            at(step)
            rec.log("review/k", rr.Scalars(float(d.k)))
            lines = [f"decision {d.id} at step {step}: k={d.k}" + (" ABORT" if d.aborted else "")]
            for i, a in enumerate(d.attempts):
                st = " ".join(f"{h}:{a.statuses.get(h) or '-'}"
                              + (f"(b={a.blocked[h]})" if a.blocked.get(h) is not None else "")
                              for h in CHECKPOINTS)
                lines.append(f"  proposal {i + 1}: k={a.k} [{st}]"
                             + (f" exception={a.exception}" if a.exception else ""))
                for h, reason in sorted(a.reasons.items()):
                    lines.append(f"    {h}: {reason}")
                if a.previews is not None:
                    for ci, h in enumerate(CHECKPOINTS):
                        for cam, frames in a.previews.items():
                            rec.log(f"review/attempt{i + 1}/h{h}/{cam}", rr.Image(self._hwc(frames[ci])))
            rec.log("review/log", rr.TextLog("\n".join(lines),
                                             level="WARN" if d.aborted or d.k == 0 else "INFO"))
            settled = d.attempts[-1] if d.attempts else None
            if settled is not None and settled.chunk is not None:
                for j, action in enumerate(settled.chunk):
                    at(step + self.action_stride * (j + 1) - 1)
                    for n, name in enumerate(self.action_names):
                        rec.log(f"action/proposed/{name}", rr.Scalars(float(action[n])))
            if settled is not None and settled.previews is not None:
                for ci, h in enumerate(CHECKPOINTS):
                    at(step + h * self.action_stride)
                    for cam, frames in settled.previews.items():
                        rec.log(f"forecast/{cam}", rr.Image(self._hwc(frames[ci])))
        for step, success, aborted in self.flags:
            at(step)
            rec.log("success", rr.Scalars(float(success)))
            rec.log("aborted", rr.Scalars(float(aborted)))
        rec.flush()
        rec.disconnect()
        return path
