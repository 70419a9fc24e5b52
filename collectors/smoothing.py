"""Chunk-boundary smoothing of the executed action stream with a filterpy Kalman filter.

Executing action chunks and replanning produces a discontinuity wherever a new chunk starts: the
first action of the new plan need not continue the last one of the old. :class:`KalmanActionSmoother`
is a TorchRL transform on the env that filters every executed ``"action"`` with a constant-velocity
Kalman filter per action dimension (filterpy's ``KalmanFilter``; state ``[position, velocity]`` per
dimension, the raw action is the measurement), one filter per env of a batched env, reset at every
episode start (the first action of an episode passes through unchanged). With ``window=w`` the
filtered action is executed only on the first ``w`` steps after each replanning boundary (read from
the executor's ``"counter"``: 1 on the first step of a decision) and the raw action elsewhere, so
the plan is followed exactly away from boundaries; the filter tracks the stream throughout.

:func:`boundary_jerk` measures what it changes: the mean norm of the action stream's third
difference over the steps whose stencil spans a boundary.

Use: ``TransformedEnv(batched_env, KalmanActionSmoother(action_dim=14, window=4))`` with the
executor as policy (the transform runs before every physics step).
"""

from __future__ import annotations

import numpy as np
import torch
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.linalg import block_diag
from tensordict import TensorDictBase
from torchrl.envs import Transform

__all__ = ["KalmanActionSmoother", "boundary_jerk", "jerk"]


def _positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


class KalmanActionSmoother(Transform):
    """Constant-velocity Kalman smoothing of ``"action"`` before each env step (see module docstring).

    Args:
        action_dim: size of the action vector.
        process_noise: variance of the white-noise acceleration driving each dimension (per step²);
            larger follows the raw stream more closely.
        measurement_noise: variance of the raw action as a measurement of the smooth stream;
            larger smooths more.
        dt: the filter's time step (1 = one control step).
        window: ``None`` smooths every step; an int ``w >= 1`` executes the filtered action only on
            the first ``w`` steps of each decision (``counter_key`` in ``1..w``).
        action_key, counter_key: the keys read (``counter_key`` only with ``window``).

    Keys: reads and rewrites ``action_key`` ``[*B, action_dim]`` on the way into the env; reads
    ``counter_key`` ``[*B, 1]`` int (the executors' step-within-decision counter) with ``window``.
    """

    def __init__(self, action_dim: int, *, process_noise: float = 1e-3, measurement_noise: float = 1e-2,
                 dt: float = 1.0, window: int | None = None, action_key="action", counter_key="counter"):
        if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim: expected an int >= 1, got {action_dim!r}")
        if window is not None and (isinstance(window, bool) or not isinstance(window, int) or window < 1):
            raise ValueError(f"window: expected None or an int >= 1, got {window!r}")
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.action_dim = action_dim
        self.q, self.r, self.dt = (_positive("process_noise", process_noise),
                                   _positive("measurement_noise", measurement_noise), _positive("dt", dt))
        self.window, self.action_key, self.counter_key = window, action_key, counter_key
        self._filters: list[KalmanFilter | None] = []

    def _new_filter(self, first: np.ndarray) -> KalmanFilter:
        d = self.action_dim
        kf = KalmanFilter(dim_x=2 * d, dim_z=d)
        one = np.array([[1.0, self.dt], [0.0, 1.0]])
        kf.F = block_diag(*([one] * d))                      # x = [p_0, v_0, p_1, v_1, ...]
        kf.H = np.zeros((d, 2 * d))
        kf.H[np.arange(d), 2 * np.arange(d)] = 1.0
        kf.Q = block_diag(*([Q_discrete_white_noise(dim=2, dt=self.dt, var=self.q)] * d))
        kf.R = np.eye(d) * self.r
        kf.x = np.zeros((2 * d, 1))
        kf.x[0::2, 0] = first
        kf.P = np.eye(2 * d) * self.r                      # start: position known to measurement accuracy
        return kf

    # episode boundaries -------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        n = int(np.prod(tensordict_reset.batch_size)) if tensordict_reset.batch_size else 1
        if len(self._filters) != n:
            self._filters = [None] * n
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        if mask is None:
            self._filters = [None] * n
        else:
            for i in np.flatnonzero(mask.reshape(n, -1).any(-1).cpu().numpy()):
                self._filters[i] = None
        return tensordict_reset

    # the action stream ----------------------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is None:
            raise KeyError(f"KalmanActionSmoother: {self.action_key!r} not found in the step input")
        if action.shape[-1] != self.action_dim:
            raise ValueError(f"{self.action_key!r}: expected [..., {self.action_dim}], got {list(action.shape)}")
        lead = action.shape[:-1]
        raw = action.detach().reshape(-1, self.action_dim).to("cpu", torch.float64).numpy()
        n = raw.shape[0]
        if len(self._filters) != n:
            self._filters = [None] * n
        use = np.ones(n, dtype=bool)
        if self.window is not None:
            counter = tensordict.get(self.counter_key, None)
            if counter is None:
                raise KeyError(f"KalmanActionSmoother(window={self.window}): {self.counter_key!r} (the executor's "
                               "step-within-decision counter) not found in the step input")
            c = counter.reshape(n, -1)[:, 0].cpu().numpy()
            use = (c >= 1) & (c <= self.window)
        out = raw.copy()
        for i in range(n):
            kf = self._filters[i]
            if kf is None:  # first action of the episode: start the filter on it, pass it through
                self._filters[i] = self._new_filter(raw[i])
                continue
            kf.predict()
            kf.update(raw[i][:, None])
            if use[i]:
                out[i] = kf.x[0::2, 0]
        tensordict.set(self.action_key, torch.as_tensor(out, dtype=action.dtype, device=action.device).reshape(*lead, -1))
        return tensordict


def jerk(actions) -> np.ndarray:
    """Third difference of an action stream ``[T, d]`` -> ``[T - 3]`` norms
    (``a_t - 3 a_{t-1} + 3 a_{t-2} - a_{t-3}`` for t = 3..T-1)."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or len(a) < 4:
        raise ValueError(f"actions: expected [T >= 4, d], got shape {list(a.shape)}")
    return np.linalg.norm(a[3:] - 3 * a[2:-1] + 3 * a[1:-2] - a[:-3], axis=-1)


def boundary_jerk(actions, boundaries) -> dict:
    """Jerk at replanning boundaries vs elsewhere.

    Args:
        actions: executed actions ``[T, d]`` of one episode.
        boundaries: bool ``[T]``, True on the first step of each decision (after the first).

    Returns ``{"boundary": mean jerk norm over steps t whose stencil t-3..t contains a boundary,
    "elsewhere": mean over the other steps, "boundaries": count}`` (NaN where there are none)."""
    j = jerk(actions)
    b = np.asarray(boundaries, dtype=bool)
    if b.shape != (len(np.asarray(actions)),):
        raise ValueError(f"boundaries: expected bool [{len(np.asarray(actions))}], got shape {list(b.shape)}")
    near = np.array([b[t - 2:t + 1].any() for t in range(3, len(b))])  # jumps between a_{t-3..t}
    return {"boundary": float(j[near].mean()) if near.any() else float("nan"),
            "elsewhere": float(j[~near].mean()) if (~near).any() else float("nan"), "boundaries": int(b[1:].sum())}
