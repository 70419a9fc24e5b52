"""What an evaluation recording holds, read back with rerun's reader (``rerun.chunk.RrdReader``).

One short PR episode of the shipped policy (``tiny-transfer-cube``, bf16 where the CPU has it) with its learned reviewer
(the one shipped with it) is evaluated with
``record=True``; its ``.rrd`` must hold the camera stream at every step, for every decision the
previews of the settled proposal under ``forecast/<cam>`` at step + 4/8/12/16 (the same images as
``review/attempt<i>/h<h>/<cam>`` at the decision step), every proposal's checkpoint previews, the
review log with each proposal's four statuses as ``eval_info.json`` has them, ``review/k``, and
executed actions equal to the first k actions of the approved (settled) proposal. So that a
decision has more than one proposal (and the recording must show the right one as executed), the
first proposal of every decision is vetoed at checkpoint 4 (:class:`VetoFirstProposal`); the
resample goes to the learned reviewer.
"""

import re
import threading

import numpy as np
import pytest

from pact_rl.collectors.review import ReviewAnswer, Reviewer
from tests.regression import shipped as S

MAX_STEPS = 100  # two decisions of the shipped policy (64 env steps per full chunk at S = 4)
CAM = "top"
STRIDE = 4  # the shipped policy's action_stride: preview h is the frame at t + h * STRIDE


class VetoFirstProposal(Reviewer):
    """``inner``, except that the first proposal of each decision (the first preview seen for a
    current frame) is rejected at checkpoint 4: every decision resamples once."""

    def __init__(self, inner):
        self.inner = inner
        self.first: dict[bytes, bytes] = {}
        self._lock = threading.Lock()

    def review(self, request):
        current = b"".join(request.current[c].tobytes() for c in sorted(request.current))
        preview4 = b"".join(request.previews[c][0].tobytes() for c in sorted(request.previews))
        with self._lock:
            first = self.first.setdefault(current, preview4)
        if first == preview4:
            return ReviewAnswer("R", 4, "scripted veto of the first proposal")
        return self.inner.review(request)

    def config(self):
        return {"inner": self.inner.describe()}


def _read(path):
    """entity -> [(step, value)] in (step, log order); images H×W×3 uint8, texts str, scalars float."""
    import rerun.chunk

    rows = {}
    for chunk in rerun.chunk.RrdReader(str(path)).store().stream().to_chunks():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "step" not in names:
            continue
        steps = batch.column("step").to_pylist()
        order = batch.column("rerun.controls.RowId").to_pylist()
        if "Image:buffer" in names:
            values = [np.asarray(b[0], np.uint8).reshape(f[0]["height"], f[0]["width"], 3)
                      for b, f in zip(batch.column("Image:buffer").to_pylist(), batch.column("Image:format").to_pylist())]
        elif "TextLog:text" in names:
            values = [t[0] for t in batch.column("TextLog:text").to_pylist()]
        elif "Scalars:scalars" in names:
            values = [float(v[0]) for v in batch.column("Scalars:scalars").to_pylist()]
        else:
            continue
        rows.setdefault(chunk.entity_path.lstrip("/"), []).extend(zip(steps, order, values))
    return {e: [(s, v) for s, _, v in sorted(r, key=lambda x: (x[0], x[1]))] for e, r in rows.items()}


def _at(rows, entity, step):
    return [v for s, v in rows.get(entity, []) if s == step]


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    from pact_rl.collectors.evaluate import evaluate

    checkpoint = S.default_reviewer()
    S.deterministic()
    out = tmp_path_factory.mktemp("rec")
    info = evaluate(task=S.TASK, protocol="pr", proposer="policy",
                    proposer_options={"checkpoint": S.POLICY, "bf16": "auto"},
                    reviewer=VetoFirstProposal(S.load_reviewer(checkpoint)),
                    episodes=1, seed=0, workers=1, out=str(out), record=True, max_steps=MAX_STEPS,
                    cameras=(CAM,), image_size=S.IMAGE_SIZE, progress=False)
    ep = info["episodes"][0]
    assert info["action_stride"] == STRIDE
    return ep, _read(out / ep["recording"]), out / ep["recording"]


def test_camera_stream_and_actions(episode):
    ep, rows, _ = episode
    steps = ep["steps"]
    assert steps > 0 and ep["decisions"]
    # every decision resampled after the scripted veto of its first proposal
    assert all(d["proposals"] >= 2 and d["attempts"][0]["k"] == 0 and "R" in d["attempts"][0]["statuses"].values()
               for d in ep["decisions"])
    cams = rows[f"cameras/{CAM}"]
    assert [s for s, _ in cams] == list(range(steps + 1))  # reset frame + one per executed step
    assert all(img.shape == (S.IMAGE_SIZE, S.IMAGE_SIZE, 3) for _, img in cams)
    assert np.abs(cams[-1][1].astype(int) - cams[0][1].astype(int)).mean() > 0  # the arms moved
    for joint in S.JOINTS:
        assert [s for s, _ in rows[f"action/executed/{joint}"]] == list(range(steps))


def test_forecast_previews_at_step_plus_h(episode):
    ep, rows, _ = episode
    for d in ep["decisions"]:
        t, n = d["step"], d["proposals"]
        attempts = sorted({int(m.group(1)) for e in rows if (m := re.fullmatch(rf"review/attempt(\d+)/h\d+/{CAM}", e))
                           and _at(rows, e, t)})
        assert attempts == list(range(1, n + 1)), (t, attempts)  # every proposal's previews, no more
        for h in (4, 8, 12, 16):
            preview = _at(rows, f"review/attempt{n}/h{h}/{CAM}", t)
            assert len(preview) == 1 and preview[0].shape == (S.IMAGE_SIZE, S.IMAGE_SIZE, 3)
            # the settled proposal's preview h is on forecast/<cam> at step t + h·S
            assert any(np.array_equal(f, preview[0]) for f in _at(rows, f"forecast/{CAM}", t + h * STRIDE)), (t, h)
            assert not np.array_equal(preview[0], _at(rows, f"cameras/{CAM}", t)[0])  # decoded, not a copy
            if n > 1 and h == 4:  # the vetoed first proposal forecast something else
                (first,) = _at(rows, f"review/attempt1/h{h}/{CAM}", t)
                assert not np.array_equal(first, preview[0])
                assert not any(np.array_equal(f, first) for f in _at(rows, f"forecast/{CAM}", t + h * STRIDE))
    forecast_steps = {s for s, _ in rows[f"forecast/{CAM}"]}
    assert forecast_steps == {d["step"] + h * STRIDE for d in ep["decisions"] for h in (4, 8, 12, 16)}


def test_review_log_and_executed_attempt(episode):
    ep, rows, _ = episode
    executed = np.stack([np.array([v for _, v in rows[f"action/executed/{j}"]]) for j in S.JOINTS], axis=-1)
    for i, d in enumerate(ep["decisions"]):
        t, k = d["step"], d["k"]
        (log,) = _at(rows, "review/log", t)
        lines = log.splitlines()
        assert lines[0].startswith(f"decision {d['id']} at step {t}: k={k}")
        props = [ln for ln in lines if re.match(r"\s+proposal \d+:", ln)]
        assert len(props) == d["proposals"]
        for a, line in zip(d["attempts"], props):
            want = " ".join(f"{h}:{a['statuses'][str(h)] or '-'}" for h in (4, 8, 12, 16))
            got = re.sub(r"\(b=\d+\)", "", line.split("[", 1)[1].rstrip("]"))
            assert got == want, (t, line, a["statuses"])
            assert f"k={a['k']}" in line
        assert _at(rows, "review/k", t) == [float(k)]
        # the executed actions are the approved prefix of the settled (last) proposal: command j is
        # logged at the env step that ends its interval, t + S(j+1) - 1, and the env executed it there
        nxt = ep["decisions"][i + 1]["step"] if i + 1 < len(ep["decisions"]) else ep["steps"]
        span = k * STRIDE
        assert nxt - t == (span if i + 1 < len(ep["decisions"]) else min(span, ep["steps"] - t))
        for s in range(t + STRIDE - 1, nxt, STRIDE):
            proposed = np.array([_at(rows, f"action/proposed/{j}", s)[-1] for j in S.JOINTS])
            np.testing.assert_allclose(executed[s], proposed, atol=1e-6, err_msg=f"step {s}")


def test_demo_sheet_reads_the_recording(episode, tmp_path):
    """pact_rl.demo reads the same recording back: its decisions match eval_info and the sheet renders."""
    from PIL import Image

    from pact_rl.demo import forecast_sheet, read_recording

    ep, _, path = episode
    rec = read_recording(path)
    got = [(d["step"], d["k"], d["proposals"], d["statuses"]) for d in rec.decisions()]
    want = [(d["step"], d["k"], d["proposals"], {int(h): s or "-" for h, s in d["statuses"].items()})
            for d in ep["decisions"]]
    assert got == want
    png = forecast_sheet([rec, rec], tmp_path / "sheet.png", steps=[ep["decisions"][0]["step"], None])
    img = np.asarray(Image.open(png))
    assert img.shape[0] > 2 * 2 * 2 * S.IMAGE_SIZE and img.shape[1] > 5 * 2 * S.IMAGE_SIZE
    # the first block's forecast row shows the first decision's preview at t+4, scaled 2x (nearest)
    d0 = ep["decisions"][0]
    prev = _at(_read(path), f"review/attempt{d0['proposals']}/h4/{CAM}", d0["step"])[0]
    big = np.repeat(np.repeat(prev, 2, 0), 2, 1)[24:-8, 8:-8]  # inside the status frame and letter
    tile = 2 * S.IMAGE_SIZE
    assert any(np.array_equal(img[y + 24:y + tile - 8, x + 8:x + tile - 8, :3], big)
               for y in range(30, 110) for x in range(200, 400))
