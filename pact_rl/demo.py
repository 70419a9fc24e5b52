"""``pact-rl demo``: the shipped world–action model closed-loop with Proposal Review, next to Full.

:func:`run_demo` loads a policy checkpoint (default: the shipped ``tiny-transfer-cube``) and its
learned reviewer, runs ``episodes`` episodes of ``task`` from env seed ``seed`` under each protocol
(default PR, then Full, on the same seeds: episode ``i`` is seed ``seed + i`` everywhere) through
:func:`pact_rl.collectors.evaluate.evaluate` with ``record=True``, and writes under ``out``::

    <out>/<protocol>/eval_info.json                 the evaluation record (pact-rl evaluate's)
    <out>/<protocol>/recordings/episode_*.rrd       one rerun recording per episode
    <out>/forecast_vs_reality.png                   forecast_sheet: one decision per episode
    <out>/protocols.png                             protocol_plot: success and mean approved k

Each run replaces what the previous one wrote there (``evaluate``'s ``overwrite=True``).

:func:`forecast_sheet` reads the recordings back with rerun's reader (``rerun.chunk.RrdReader``):
for one decision per episode it puts the settled proposal's decoded previews at t+4/8/12/16 (the
``review/attempt<i>/h<h>/<cam>`` entities at the decision step t, ``i`` the last proposal) above
the real frames at t+4/8/12/16 (``cameras/<cam>``), captioned with the episode, t, k and the four
review statuses (``review/log``).
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np

__all__ = ["DEFAULT_POLICY", "DEFAULT_PROTOCOLS", "run_demo", "forecast_sheet", "protocol_plot",
           "read_recording", "Recording", "demo_table"]

DEFAULT_POLICY = "tiny-transfer-cube"
DEFAULT_TASK = "transfer_cube"  # where the checkpoint records no training task
DEFAULT_PROTOCOLS = ("pr", "full")
CHECKPOINTS = (4, 8, 12, 16)
STATUS_COLOURS = {"A": (46, 160, 67), "R": (207, 34, 46), "U": (219, 141, 0), "-": (140, 140, 140)}
PROTOCOL_COLOURS = {"pr": (31, 111, 235), "full": (110, 118, 129), "fixed12": (154, 103, 234),
                    "fixed6": (191, 135, 0)}
_DECISION = re.compile(r"^decision (\d+) at step (\d+): k=(\d+)( ABORT)?")
_PROPOSAL = re.compile(r"^\s+proposal (\d+): k=(\d+) \[(.*?)\]")
_STATUS = re.compile(r"(\d+):([ARU-])")


# ------------------------------------------------------------------------------ reading a recording
class Recording:
    """One evaluation recording read back (``collectors/eval_recording.py`` entities), by entity:
    images as ``[(step, H×W×3 uint8)]``, texts as ``[(step, str)]``, scalars as ``[(step, float)]``,
    each in step order (rows of one step in the order they were logged)."""

    def __init__(self, path: str | Path, rows: dict[str, list]):
        self.path = Path(path)
        self.rows = rows

    @property
    def entities(self) -> list[str]:
        return sorted(self.rows)

    def images(self, entity: str) -> list[tuple[int, np.ndarray]]:
        return [(s, v) for s, v in self.rows.get(entity, []) if isinstance(v, np.ndarray)]

    def texts(self, entity: str) -> list[tuple[int, str]]:
        return [(s, v) for s, v in self.rows.get(entity, []) if isinstance(v, str)]

    def scalars(self, entity: str) -> list[tuple[int, float]]:
        return [(s, v) for s, v in self.rows.get(entity, []) if isinstance(v, float)]

    def frame(self, entity: str, step: int) -> np.ndarray | None:
        """The first image of ``entity`` logged at ``step`` (``None`` if there is none)."""
        return next((v for s, v in self.images(entity) if s == step), None)

    def decisions(self) -> list[dict]:
        """Every decision of ``review/log``: ``{"id", "step", "k", "aborted", "proposals",
        "statuses"}`` (``statuses``: the settled, i.e. last, proposal's ``{h: "A"|"R"|"U"|"-"}``)."""
        out = []
        for step, text in self.texts("review/log"):
            lines = text.splitlines()
            m = _DECISION.match(lines[0]) if lines else None
            if m is None:
                continue
            proposals = [p for p in map(_PROPOSAL.match, lines[1:]) if p]
            statuses = {h: "-" for h in CHECKPOINTS}
            if proposals:
                statuses.update({int(h): s for h, s in _STATUS.findall(proposals[-1].group(3))})
            out.append({"id": int(m.group(1)), "step": step, "k": int(m.group(3)), "aborted": bool(m.group(4)),
                        "proposals": len(proposals), "statuses": statuses})
        return out


def _image(buffer, fmt) -> np.ndarray:
    channels = {1: 1, 2: 3, 3: 4}.get(fmt.get("color_model"), 3)  # L, RGB, RGBA
    img = np.asarray(buffer, dtype=np.uint8).reshape(fmt["height"], fmt["width"], channels)
    return img[..., :3] if channels >= 3 else np.repeat(img, 3, axis=-1)


def read_recording(path: str | Path) -> Recording:
    """Read an evaluation ``.rrd`` with ``rerun.chunk.RrdReader``: every entity's images, texts and
    scalars on the ``step`` timeline (static rows, e.g. ``episode``, at step ``-1``)."""
    import rerun.chunk

    rows: dict[str, list] = {}
    for chunk in rerun.chunk.RrdReader(str(path)).store().stream().to_chunks():
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        n = batch.num_rows
        steps = batch.column("step").to_pylist() if "step" in names else [-1] * n
        order = batch.column("rerun.controls.RowId").to_pylist() if "rerun.controls.RowId" in names else range(n)
        values: list = [None] * n
        if "Image:buffer" in names:
            buffers, formats = batch.column("Image:buffer").to_pylist(), batch.column("Image:format").to_pylist()
            values = [None if b is None else _image(b[0], f[0]) for b, f in zip(buffers, formats)]
        else:
            for col in ("TextLog:text", "TextDocument:text"):
                if col in names:
                    values = [None if t is None else str(t[0]) for t in batch.column(col).to_pylist()]
                    break
            else:
                if "Scalars:scalars" in names:
                    values = [None if v is None else float(v[0]) for v in batch.column("Scalars:scalars").to_pylist()]
        rows.setdefault(entity, []).extend(
            (s if s is not None else -1, o, v) for s, o, v in zip(steps, order, values) if v is not None)
    return Recording(path, {e: [(s, v) for s, _, v in sorted(r, key=lambda x: (x[0], x[1]))]
                            for e, r in rows.items()})


# ------------------------------------------------------------------------------ forecast sheet
def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the bitmap font only
        return ImageFont.load_default()


def _pick_decision(rec: Recording, camera: str, action_stride: int = 1) -> dict | None:
    """The decision shown for an episode: among those with k > 0 whose real frames at t+16·S exist,
    the one with the most motion between t and t+16·S (what the forecast had to predict); else the
    first decision."""
    decisions = rec.decisions()
    frames = {s: v for s, v in rec.images(f"cameras/{camera}")}
    best, score = None, -1.0
    end = CHECKPOINTS[-1] * action_stride
    for d in decisions:
        t = d["step"]
        if d["k"] > 0 and t in frames and t + end in frames:
            motion = float(np.abs(frames[t + end].astype(np.int16) - frames[t].astype(np.int16)).mean())
            if motion > score:
                best, score = d, motion
    return best or (decisions[0] if decisions else None)


def forecast_sheet(recordings, path: str | Path, *, camera: str = "top", scale: int = 2,
                   labels: list[str] | None = None, steps: list[int | None] | None = None,
                   action_stride: int = 1) -> Path:
    """A PNG "forecast vs reality" sheet: one block per recording (episode).

    Each block: a caption (``labels[i]`` or the recording's file name, the decision step t, k, the
    settled proposal's four review statuses and the proposals made), the forecast row — that
    proposal's decoded previews at t+4/8/12/16, framed in the colour of their review status
    (green A, red R, amber U) — above the real row: the frame the decision saw at t, then the real
    frames at t+4/8/12/16. Frames after t+k followed the next decision's proposal (the robot
    replanned at t+k). ``steps[i]`` picks the decision at that step (default
    :func:`_pick_decision`: the most motion among decisions with k > 0). ``action_stride`` S: the
    policy's env steps per policy step; checkpoint h is the env step t + h·S (eval_info.json's
    ``action_stride``).
    """
    from PIL import Image, ImageDraw

    recs = [r if isinstance(r, Recording) else read_recording(r) for r in recordings]
    if not recs:
        raise ValueError("forecast_sheet: no recordings")
    size = None
    for r in recs:
        imgs = r.images(f"cameras/{camera}")
        if imgs:
            size = imgs[0][1].shape[:2]
            break
    if size is None:
        raise ValueError(f"forecast_sheet: no cameras/{camera} frames in {[str(r.path) for r in recs]}")
    h, w = size[0] * scale, size[1] * scale
    pad, label_w, cap_h, head_h = 6, 92, 44, 18
    block_h = cap_h + head_h + 2 * (h + pad) + pad
    width = label_w + 5 * (w + pad) + pad
    sheet = Image.new("RGB", (width, block_h * len(recs)), "white")
    draw = ImageDraw.Draw(sheet)
    f_cap, f_small = _font(15), _font(12)
    for i, rec in enumerate(recs):
        y0 = i * block_h
        chosen = None
        if steps is not None and i < len(steps) and steps[i] is not None:
            chosen = next((d for d in rec.decisions() if d["step"] == steps[i]), None)
        d = chosen or _pick_decision(rec, camera, action_stride)
        label = labels[i] if labels and i < len(labels) else rec.path.stem
        if i:
            draw.line([(0, y0), (width, y0)], fill=(200, 200, 200), width=2)
        if d is None:
            draw.text((pad, y0 + pad), f"{label}: no decision recorded", fill="black", font=f_cap)
            continue
        t, k = d["step"], d["k"]
        st = "  ".join(f"{hh}:{d['statuses'][hh]}" for hh in CHECKPOINTS)
        draw.text((pad, y0 + 4), f"{label}   decision at step t={t}   k={k}"
                  f"{' (aborted)' if d['aborted'] else ''}   reviews {st}   "
                  f"{d['proposals']} proposal{'s' if d['proposals'] != 1 else ''}", fill="black", font=f_cap)
        if k == 0:
            done = "nothing of it was executed"
        else:
            done = f"the robot executed its first {k} actions (frames t+1..t+{k * action_stride})" + (
                ", then replanned: later frames follow the next decision's proposal" if k < 16 else "")
        note = (f"forecast: the {'approved' if k else 'last rejected'} proposal's decoded previews; "
                f"real: what the camera saw; {done}")
        draw.text((pad, y0 + 24), note, fill=(80, 80, 80), font=f_small)
        yh = y0 + cap_h
        for c, off in enumerate((0, *CHECKPOINTS)):
            draw.text((label_w + pad + c * (w + pad) + 2, yh), "t (now)" if off == 0 else f"t+{off * action_stride}",
                      fill="black", font=f_small)
        rows = (("forecast", _settled_previews(rec, t, camera)),
                ("real", {off: rec.frame(f"cameras/{camera}", t + off * action_stride) for off in (0, *CHECKPOINTS)}))
        for r, (name, frames) in enumerate(rows):
            y = yh + head_h + r * (h + pad)
            draw.text((pad, y + h // 2 - 8), name, fill="black", font=f_cap)
            for c, off in enumerate((0, *CHECKPOINTS)):
                x = label_w + pad + c * (w + pad)
                frame = frames.get(off)
                if frame is None:
                    if not (name == "forecast" and off == 0):
                        draw.rectangle([x, y, x + w - 1, y + h - 1], fill=(235, 235, 235))
                        draw.text((x + 6, y + h // 2 - 6), "episode over" if name == "real" else "no preview",
                                  fill=(120, 120, 120), font=f_small)
                    continue
                sheet.paste(Image.fromarray(frame).resize((w, h), Image.NEAREST), (x, y))
                if name == "forecast":
                    colour = STATUS_COLOURS.get(d["statuses"].get(off, "-"), STATUS_COLOURS["-"])
                    draw.rectangle([x, y, x + w - 1, y + h - 1], outline=colour, width=4)
                    draw.text((x + 6, y + 4), d["statuses"].get(off, "-"), fill=colour, font=f_cap)
                elif off > k > 0:
                    draw.text((x + 6, y + 4), "replanned", fill=(255, 255, 255), font=f_small)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path, optimize=True)
    return path


def _settled_previews(rec: Recording, step: int, camera: str) -> dict[int, np.ndarray]:
    """The last proposal's previews at ``step`` (``review/attempt<i>/h<h>/<camera>``, largest i)."""
    attempts = sorted({int(m.group(1)) for e in rec.rows
                       if (m := re.fullmatch(rf"review/attempt(\d+)/h\d+/{re.escape(camera)}", e))
                       and any(s == step for s, _ in rec.rows[e])}, reverse=True)
    if not attempts:
        return {}
    return {h: f for h in CHECKPOINTS
            if (f := rec.frame(f"review/attempt{attempts[0]}/h{h}/{camera}", step)) is not None}


# ------------------------------------------------------------------------------ protocol plot
def protocol_plot(infos: dict[str, dict], path: str | Path) -> Path:
    """A PNG of two bar panels over the protocols of ``infos`` (protocol → ``eval_info``): success
    rate with its 95% Wilson interval and ``successes/episodes``, and the mean approved horizon k
    (decisions with k > 0; Full is 16 by construction)."""
    from PIL import Image, ImageDraw

    names = list(infos)
    if not names:
        raise ValueError("protocol_plot: no protocols")
    panel_w, panel_h, margin = 330, 300, 44
    img = Image.new("RGB", (2 * (panel_w + margin), panel_h), "white")
    draw = ImageDraw.Draw(img)
    f_title, f_small = _font(15), _font(12)
    episodes = infos[names[0]]["aggregate"]["episodes"]
    panels = (("success rate (95% Wilson)", 1.0, lambda a: a["success_rate"], lambda a: a["wilson_95"],
               lambda a: f"{a['successes']}/{a['episodes']}"),
              ("mean approved horizon k", 16.0, lambda a: a["mean_approved_horizon"] or 0.0, lambda a: None,
               lambda a: "-" if a["mean_approved_horizon"] is None else f"{a['mean_approved_horizon']:.1f}"))
    for p, (title, top, value, interval, text) in enumerate(panels):
        x0 = margin + p * (panel_w + margin)
        y_top, y_bot = 54, panel_h - 40
        draw.text((x0, 8), title, fill="black", font=f_title)
        draw.line([(x0, y_top), (x0, y_bot), (x0 + panel_w - 40, y_bot)], fill="black")
        for frac in (0.0, 0.5, 1.0):
            y = y_bot - frac * (y_bot - y_top)
            draw.line([(x0 - 4, y), (x0, y)], fill="black")
            tick = f"{frac * top:.0%}" if top == 1.0 else f"{frac * top:.0f}"
            draw.text((x0 - 40, y - 7), tick, fill="black", font=f_small)
        bw = min(70, (panel_w - 60) // max(len(names), 1) - 16)
        for i, name in enumerate(names):
            a = infos[name]["aggregate"]
            x = x0 + 16 + i * (bw + 16)
            v = float(value(a))
            y = y_bot - v / top * (y_bot - y_top)
            draw.rectangle([x, min(y, y_bot - 1), x + bw, y_bot], fill=PROTOCOL_COLOURS.get(name, (100, 100, 100)))
            ci = interval(a)
            if ci:
                lo, hi = (y_bot - c / top * (y_bot - y_top) for c in ci)
                cx = x + bw // 2
                draw.line([(cx, lo), (cx, hi)], fill="black", width=2)
                draw.line([(cx - 6, lo), (cx + 6, lo)], fill="black", width=2)
                draw.line([(cx - 6, hi), (cx + 6, hi)], fill="black", width=2)
            draw.text((x + 2, min(y, y_bot) - 18), text(a), fill="black", font=f_small)
            draw.text((x + 2, y_bot + 6), name.upper() if name == "pr" else name, fill="black", font=f_title)
    draw.text((margin, panel_h - 16), f"{episodes} episodes per protocol, same seeds", fill=(90, 90, 90),
              font=f_small)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, optimize=True)
    return path


# ------------------------------------------------------------------------------ the demo
def _fmt_s(v) -> str:
    return "-" if v is None else f"{v:.2f} s"


def demo_table(infos: dict[str, dict]) -> str:
    """The printed table: success, mean k, proposals per decision, latency p50 per protocol."""
    header = (f"{'protocol':<9} {'success':>12} {'mean k':>7} {'proposals/decision':>19} "
              f"{'decision p50':>13} {'review p50':>11}")
    lines = [header, "-" * len(header)]
    for name, info in infos.items():
        a = info["aggregate"]
        mah, ppd = a["mean_approved_horizon"], a["proposals_per_decision"]
        lat = a["latency_s"]
        success = f"{a['successes']}/{a['episodes']} ({a['success_rate']:.0%})"
        lines.append(f"{name:<9} {success:>12} "
                     f"{'-' if mah is None else f'{mah:.2f}':>7} {'-' if ppd is None else f'{ppd:.2f}':>19} "
                     f"{_fmt_s(lat['decision']['p50']):>13} {_fmt_s(lat['review']['p50']):>11}")
    return "\n".join(lines)


def default_reviewer(checkpoint: str) -> str:
    """The reviewer shipped with policy ``checkpoint`` (a shipped name or folder), or a
    ``FileNotFoundError`` saying to pass ``--reviewer-checkpoint``."""
    from pact_rl import pretrained

    try:
        if pretrained.has_reviewer(checkpoint):
            return str(checkpoint)
    except ValueError:
        pass
    raise FileNotFoundError(f"the policy {checkpoint!r} ships no learned reviewer (no reviewer/reviewer.json); "
                            f"pass --reviewer-checkpoint PATH (a folder written by recipes/train_reviewer.py)")


def run_demo(*, task: str | None = None, seed: int = 0, episodes: int = 2,
             protocols=DEFAULT_PROTOCOLS, checkpoint: str = DEFAULT_POLICY, reviewer_checkpoint: str | None = None,
             workers: int | None = None, max_steps: int = 400, out: str | Path = "runs/demo",
             cameras=("top",), image_size: int = 96, bf16="auto", progress: bool = True, echo=print) -> dict:
    """Run the demo (module docstring); returns ``{"infos": {protocol: eval_info}, "sheet",
    "plot", "wall_s", "precision"}``. ``checkpoint``: a shipped policy name or a checkpoint folder;
    ``task``: the env task (default: the one the checkpoint was trained on, where it records one,
    else ``transfer_cube``, so ``checkpoint="tiny-insertion"`` runs insertion); ``bf16``: ``"auto"``
    (bf16 autocast only where the CPU computes it natively,
    ``pact_rl.precision.resolve_bf16``), ``"true"`` or ``"false"``; ``reviewer_checkpoint``: a
    reviewer folder or a shipped policy name (default: the reviewer shipped with ``checkpoint``);
    ``workers``: env workers per protocol (default ``min(episodes, 2)``); ``echo``: where the
    precision, the table and paths go (``None``: nowhere)."""
    from pact_rl.collectors.evaluate import EvalConfig, evaluate
    from pact_rl.precision import resolve_bf16

    echo = echo or (lambda *a, **k: None)
    if task is None:  # the checkpoint's own task (an unknown checkpoint fails here, naming the shipped ones)
        from pact_rl import pretrained
        from pact_rl.collectors.eval_info import trained_task

        task = trained_task(pretrained.resolve(checkpoint)) or DEFAULT_TASK
    precision = resolve_bf16(bf16, "cpu")  # once, for every protocol; a bad value fails here
    protocols = tuple(protocols)
    if not protocols:
        raise ValueError("protocols: expected at least one of pr, full, fixed12, fixed6")
    if len(set(protocols)) != len(protocols):
        raise ValueError(f"protocols: each at most once, got {list(protocols)}")
    if "pr" in protocols and reviewer_checkpoint is None:
        reviewer_checkpoint = default_reviewer(checkpoint)
    workers = workers if workers is not None else min(episodes, 2)
    echo(f"precision: {precision.reason}")
    out = Path(out)
    t0 = time.perf_counter()
    infos = {}
    for protocol in protocols:
        pr = protocol == "pr"
        cfg = EvalConfig(task=task, protocol=protocol, proposer="policy",
                         proposer_options={"checkpoint": str(checkpoint), "bf16": precision.requested},
                         reviewer="learned" if pr else None,
                         reviewer_options={"checkpoint": str(reviewer_checkpoint)} if pr else {},
                         episodes=episodes, seed=seed, workers=workers, out=str(out / protocol), record=True,
                         max_steps=max_steps, cameras=tuple(cameras), image_size=image_size, progress=progress,
                         overwrite=True)  # the demo writes the same folders every time it runs
        infos[protocol] = evaluate(cfg)
    sheet_protocol = "pr" if "pr" in infos else protocols[0]
    info = infos[sheet_protocol]
    recordings = [out / sheet_protocol / e["recording"] for e in info["episodes"]]
    labels = [f"{sheet_protocol.upper() if sheet_protocol == 'pr' else sheet_protocol} · episode {e['index']} "
              f"(seed {e['seed']}, {'success' if e['success'] else e['termination']})" for e in info["episodes"]]
    sheet = forecast_sheet(recordings, out / "forecast_vs_reality.png", camera=tuple(cameras)[0], labels=labels,
                           action_stride=int(info.get("action_stride", 1)))
    plot = protocol_plot(infos, out / "protocols.png")
    wall = time.perf_counter() - t0
    seeds = info["seeds"]
    echo(f"{task}: {episodes} episode{'s' if episodes != 1 else ''} per protocol on seeds {seeds[0]}..{seeds[-1]}, "
         f"policy {checkpoint} ({precision.dtype})" + (f", reviewer {reviewer_checkpoint}" if "pr" in infos else ""))
    echo(demo_table(infos))
    for protocol in infos:
        echo(f"{protocol}: {out / protocol / 'eval_info.json'}   recordings: {out / protocol / 'recordings'}/")
    echo(f"forecast vs reality: {sheet}")
    echo(f"protocol plot:       {plot}")
    first = out / sheet_protocol / info["episodes"][0]["recording"]
    echo(f"view a recording:    rerun {first}")
    echo(f"wall time {wall:.0f} s")
    return {"infos": infos, "sheet": sheet, "plot": plot, "wall_s": wall, "precision": precision.as_dict()}
