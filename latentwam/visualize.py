"""Pictures: scene-query attention maps over the camera crops (paper Fig. 4) and loss curves from the
metrics log. Drawn with OpenCV only (no matplotlib dependency).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import cv2
import numpy as np
import torch

from cache.index import read_samples_table
from cache.reader import CacheReader
from cache.sample import COMMAND_NAMES
from wamcore.device import resolve_device

from latentwam.checkpoint import load_trained_model
from latentwam.cache_fit import check_cache_compatible
from latentwam.errors import LatentWAMError
from latentwam.evaluate import model_batch

# Distinct BGR colours (Tableau 10) for the curves.
_PALETTE = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
            (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]
_FONT = cv2.FONT_HERSHEY_SIMPLEX


class PlotError(LatentWAMError):
    """The metrics log cannot be plotted (missing, unreadable, or without the requested series)."""


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """The records of a metrics JSONL file; a torn last line (a run killed mid-write) is ignored."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise PlotError(f"{path}: cannot read metrics log ({exc.strerror})") from exc
    records = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                continue
            raise PlotError(f"{path}:{i + 1}: not a JSON line") from None
    return records


def loss_series(records: Iterable[dict[str, Any]], keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """name -> (n, 2) array of (step, value); by default every ``loss*`` key of the step records and every
    ``val/loss*`` key of the validation records."""
    series: dict[str, list[tuple[float, float]]] = {}
    for r in records:
        if "step" not in r:
            continue
        for k, v in r.items():
            wanted = (k in keys) if keys else (k.startswith("loss") or k.startswith("val/loss"))
            if wanted and isinstance(v, (int, float)) and math.isfinite(v):
                series.setdefault(k, []).append((float(r["step"]), float(v)))
    return {k: np.asarray(v, np.float64) for k, v in series.items()}


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if hi <= lo:
        return [lo]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=raw)
    first = math.ceil(lo / step) * step
    return [first + i * step for i in range(int((hi - first) / step) + 1)]


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.2e}"


@dataclass(frozen=True)
class _Axes:
    """The plot area (pixels) and the data range it shows; ``log_y`` plots log10 of the values."""

    left: int
    top: int
    width: int
    height: int
    x_lo: float
    x_hi: float
    y_lo: float
    y_hi: float
    log_y: bool

    def ty(self, v):
        return np.log10(v) if self.log_y else v

    def px(self, s, v) -> np.ndarray:
        x = self.left + (np.asarray(s) - self.x_lo) / (self.x_hi - self.x_lo) * self.width
        y = self.top + (self.y_hi - self.ty(np.asarray(v))) / (self.y_hi - self.y_lo) * self.height
        return np.stack([x, y], -1)


def _fit_axes(series: dict[str, np.ndarray], size_wh: tuple[int, int], log_y: bool | None) -> _Axes:
    """The axes that show every series with 5% vertical padding (log-scaled y by the rule of plot_curves)."""
    W, H = size_wh
    left, right, top, bottom = 80, 250, 45, 55
    allv = np.concatenate([v[:, 1] for v in series.values()])
    alls = np.concatenate([v[:, 0] for v in series.values()])
    if log_y is None:
        log_y = bool(allv.min() > 0 and allv.max() / allv.min() > 20)
    ty = np.log10 if log_y else (lambda x: x)
    y_lo, y_hi = float(ty(allv.min())), float(ty(allv.max()))
    if y_hi - y_lo < 1e-12:
        y_lo, y_hi = y_lo - 0.5, y_hi + 0.5
    pad = 0.05 * (y_hi - y_lo)
    x_lo, x_hi = float(alls.min()), float(alls.max())
    if x_hi <= x_lo:
        x_hi = x_lo + 1
    return _Axes(left, top, W - left - right, H - top - bottom, x_lo, x_hi, y_lo - pad, y_hi + pad, log_y)


def _draw_grid(img: np.ndarray, ax: _Axes, title: str) -> None:
    """Grid lines with tick labels, the frame, the x label and the title."""
    if ax.log_y:
        yt = [m * 10.0**e for e in range(math.floor(ax.y_lo), math.ceil(ax.y_hi) + 1) for m in (1, 2, 5)
              if ax.y_lo <= math.log10(m * 10.0**e) <= ax.y_hi]
        if len(yt) < 2:  # less than a decade visible: ticks evenly spaced in log space
            yt = [10.0**e for e in np.linspace(ax.y_lo, ax.y_hi, 5)[1:-1]]
    else:
        yt = _nice_ticks(ax.y_lo, ax.y_hi)
    left, top, pw, ph = ax.left, ax.top, ax.width, ax.height
    for v in yt:
        y = int(round(top + (ax.y_hi - ax.ty(v)) / (ax.y_hi - ax.y_lo) * ph))
        cv2.line(img, (left, y), (left + pw, y), (225, 225, 225), 1)
        cv2.putText(img, _fmt(v), (5, y + 4), _FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    for s in _nice_ticks(ax.x_lo, ax.x_hi, 6):
        x = int(round(left + (s - ax.x_lo) / (ax.x_hi - ax.x_lo) * pw))
        cv2.line(img, (x, top), (x, top + ph), (225, 225, 225), 1)
        cv2.putText(img, _fmt(s), (x - 15, top + ph + 20), _FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    cv2.putText(img, "step", (left + pw // 2 - 15, img.shape[0] - 12), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, title + (" (log scale)" if ax.log_y else ""), (left, 28), _FONT, 0.65, (0, 0, 0), 1,
                cv2.LINE_AA)


def _draw_series(img: np.ndarray, ax: _Axes, series: dict[str, np.ndarray]) -> None:
    """One polyline per series (a dot for a single point; the total loss thicker) and its legend entry."""
    for i, (name, v) in enumerate(sorted(series.items())):
        colour = _PALETTE[i % len(_PALETTE)]
        pts = np.round(ax.px(v[:, 0], v[:, 1])).astype(np.int32)
        if len(pts) == 1:
            cv2.circle(img, tuple(int(c) for c in pts[0]), 3, colour, -1, cv2.LINE_AA)
        else:
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, 2 if name == "loss" else 1, cv2.LINE_AA)
        ly = ax.top + 18 + 20 * i
        x0 = ax.left + ax.width
        cv2.line(img, (x0 + 15, ly - 4), (x0 + 40, ly - 4), colour, 2)
        cv2.putText(img, name, (x0 + 46, ly), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)


def plot_curves(series: dict[str, np.ndarray], out: str | Path, *, title: str = "loss",
                size_wh: tuple[int, int] = (1100, 650), log_y: bool | None = None) -> Path:
    """Draw the series to a PNG: one polyline each, axes with ticks, a legend. Log-scaled y when all values
    are positive and span more than a factor of 20 (unless ``log_y`` says otherwise)."""
    series = {k: v for k, v in series.items() if len(v)}
    if not series:
        raise PlotError("nothing to plot: no loss values in the metrics log")
    img = np.full((size_wh[1], size_wh[0], 3), 255, np.uint8)
    ax = _fit_axes(series, size_wh, log_y)
    _draw_grid(img, ax, title)
    _draw_series(img, ax, series)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise PlotError(f"{out}: cannot write PNG")
    return out


def plot_metrics(metrics_path: str | Path, out: str | Path, keys: Sequence[str] | None = None) -> Path:
    """Loss curves of a training run's ``metrics.jsonl`` (a file or the run directory) to ``out``."""
    metrics_path = Path(metrics_path)
    if metrics_path.is_dir():
        metrics_path = metrics_path / "metrics.jsonl"
    series = loss_series(read_metrics(metrics_path), keys)
    if keys:
        missing = [k for k in keys if k not in series]
        if missing:
            raise PlotError(f"{metrics_path}: no values for {missing}")
    return plot_curves(series, out, title=f"loss curves: {metrics_path.parent.name}")


# ----------------------------------------------------------------------------------------------- attention


def attention_overlay(image: np.ndarray, attn_hw: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """(H, W, 3) RGB uint8 crop + (h, w) attention over its patches -> (H, W, 3) BGR uint8 heat-map overlay.

    The map is normalised to [0, 1] per view (Fig. 4 compares where attention goes, not its scale) and
    upsampled with bicubic interpolation from the patch grid to the pixels."""
    H, W = image.shape[:2]
    a = attn_hw.astype(np.float32)
    a = (a - a.min()) / max(float(a.max() - a.min()), 1e-12)
    heat = cv2.resize(a, (W, H), interpolation=cv2.INTER_CUBIC).clip(0, 1)
    heat = cv2.applyColorMap((heat * 255).astype(np.uint8), cv2.COLORMAP_JET)
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    return cv2.addWeighted(bgr, 1 - alpha, heat, alpha, 0)


def pick_samples_by_command(commands: np.ndarray, order: Sequence[int] = (1, 2, 0)) -> list[int]:
    """One sample index per command, in Fig. 4's order (straight, right, left), for the commands present."""
    picks = []
    for c in order:
        hits = np.flatnonzero(commands == c)
        if len(hits):
            picks.append(int(hits[len(hits) // 2]))
    return picks


def render_attention(checkpoint: str | Path, cache: str | Path, out: str | Path, *,
                     samples: Sequence[int | str] | None = None, num_layers: int = 1,
                     device: str | torch.device = "cpu") -> Path:
    """Scene-query -> patch attention of the last ``num_layers`` encoder blocks over the current frame's
    camera crops (paper Fig. 4): one row per sample, the views side by side, averaged over the layers, heads
    and the N scene queries of each view. By default one sample per driving command (straight, right, left).
    """
    device = resolve_device(str(device))  # auto, cpu, cuda or cuda:N; an unusable GPU fails here, in one line
    reader = CacheReader(cache, features=False)
    if samples:  # first: a sample that is not in the cache fails before the model is loaded
        idx = [reader.resolve_sample(s) for s in samples]
    else:
        idx = pick_samples_by_command(read_samples_table(cache).command) or [0]
    model, experiment, info = load_trained_model(checkpoint, device=device)
    check_cache_compatible(str(cache), reader.layout, experiment.model, info.get("trained_on"), reader.attrs)
    if not experiment.model.encoder.use_scene_queries:
        raise PlotError("attention maps need scene queries; the checkpoint's model.encoder.use_scene_queries is false")
    depth = len(model.backbone.blocks)
    if not 1 <= num_layers <= depth:
        raise PlotError(f"--layers {num_layers}: the checkpoint's encoder has {depth} blocks; give 1..{depth}")
    batch = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in reader.get_batch(idx).items()}
    with torch.no_grad():
        attn = model.attention_maps(model_batch(batch, experiment, device), num_layers=num_layers)
    attn = attn[:, 0].float().mean(dim=(2, 3, 4)).cpu().numpy()  # (B, M, h, w): mean over layers, heads, queries
    cur = int(batch["current_index"][0])
    images = batch["images"][:, cur].numpy()  # (B, M, H, W, 3)
    cameras = reader.layout.cameras
    rows = []
    for b, sample in enumerate(idx):
        tiles = [attention_overlay(images[b, m], attn[b, m]) for m in range(images.shape[1])]
        row = np.concatenate(tiles, axis=1)
        cmd = COMMAND_NAMES[int(batch["command"][b])]
        label = f"sample {sample} {reader.tokens[sample]}  command: {cmd}   views: {' | '.join(cameras)}"
        band = np.full((26, row.shape[1], 3), 255, np.uint8)
        cv2.putText(band, label, (6, 18), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([band, row], axis=0))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), np.concatenate(rows, axis=0)):
        raise PlotError(f"{out}: cannot write PNG")
    return out
