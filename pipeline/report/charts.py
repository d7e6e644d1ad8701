"""SVG charts of the report: the latent scatter (hub marked) and line charts (log scale when it helps)."""

from __future__ import annotations

import html
import math
from collections.abc import Sequence

import numpy as np

from pipeline.report.tables import fmt

# Colours of the SVG charts (matplotlib's tab10), cycled per series.
_PALETTE = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)


def _nice_ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    start = math.ceil(lo / step - 1e-9) * step
    return [round(start + i * step, 12) for i in range(int((hi - start) / step + 1e-9) + 1)]


def svg_scatter(z: np.ndarray, ids: Sequence[str], width: int = 640, height: int = 520) -> str:
    """Equal-scale scatter of (N, 2) points with tooltips, the origin (hub) marked by a star."""
    m = dict(left=56, right=18, top=14, bottom=44)
    pts = np.vstack([z, np.zeros((1, 2))])  # the hub is always in view
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = max(float((hi - lo).max()), 1e-12) * 1.08
    mid = (lo + hi) / 2
    pw, ph = width - m["left"] - m["right"], height - m["top"] - m["bottom"]
    scale = min(pw, ph) / span  # same pixels per unit on both axes: distances in the plot are faithful
    x0, x1 = mid[0] - pw / scale / 2, mid[0] + pw / scale / 2
    y0, y1 = mid[1] - ph / scale / 2, mid[1] + ph / scale / 2

    def sx(x):
        return m["left"] + (x - x0) * scale

    def sy(y):
        return m["top"] + ph - (y - y0) * scale

    out = [
        f'<svg class="chart" id="latent-scatter" xmlns="http://www.w3.org/2000/svg" width="{width}" '
        f'height="{height}" viewBox="0 0 {width} {height}">'
    ]
    out += _svg_axes(_nice_ticks(x0, x1), _nice_ticks(y0, y1), sx, sy, x0, x1, y0, y1, "PC 1", "PC 2", width, height, m)
    for (x, y), sid in zip(z, ids, strict=True):
        out.append(
            f'<circle class="pt" cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="4" fill="{_PALETTE[0]}" '
            f'fill-opacity="0.75"><title>{html.escape(sid)} ({fmt(x)}, {fmt(y)})</title></circle>'
        )
    hx, hy = sx(0.0), sy(0.0)
    star = " ".join(
        f"{hx + r * math.sin(k * math.pi / 5):.1f},{hy - r * math.cos(k * math.pi / 5):.1f}"
        for k, r in zip(range(10), [9, 3.8] * 5, strict=True)
    )
    out.append(
        f'<polygon id="hub-marker" points="{star}" fill="#d62728" stroke="#fff" stroke-width="0.8">'
        f"<title>hub (z = 0)</title></polygon>"
    )
    out.append(f'<text x="{hx + 10:.1f}" y="{hy - 8:.1f}" fill="#d62728">hub</text>')
    out.append("</svg>")
    return "".join(out)


def svg_lines(
    series: list[tuple[str, np.ndarray]],
    xlabel: str,
    ylabel: str,
    width: int = 720,
    height: int = 380,
    chart_id: str = "loss-chart",
) -> str:
    """Line chart of several (K, 2) series; log y when all values are positive and span > 1.5 decades.
    The legend sits under the plot, one line per series, so that long names are never cut."""
    legend_h = 18 * len(series) + 6
    m = dict(left=64, right=18, top=14, bottom=44 + legend_h)
    height += legend_h
    allp = np.vstack([a[np.isfinite(a).all(axis=1)] for _, a in series])
    ys = allp[:, 1]
    log = bool((ys > 0).all() and ys.max() / ys.min() > 10**1.5)
    fy = np.log10 if log else (lambda v: v)
    x0, x1 = float(allp[:, 0].min()), float(allp[:, 0].max())
    if x1 <= x0:
        x0, x1 = x0 - 1, x1 + 1
    ty = fy(ys)
    y0, y1 = float(ty.min()), float(ty.max())
    pad = (y1 - y0) * 0.05 or abs(y0) * 0.1 or 1.0
    y0, y1 = y0 - pad, y1 + pad
    pw, ph = width - m["left"] - m["right"], height - m["top"] - m["bottom"]

    def sx(x):
        return m["left"] + (x - x0) / (x1 - x0) * pw

    def sy(y):
        return m["top"] + ph - (y - y0) / (y1 - y0) * ph

    yt, ylab = _log_ticks(y0, y1) if log else (_nice_ticks(y0, y1), None)
    out = [
        f'<svg class="chart" id="{chart_id}" xmlns="http://www.w3.org/2000/svg" width="{width}" '
        f'height="{height}" viewBox="0 0 {width} {height}">'
    ]
    out += _svg_axes(
        _nice_ticks(x0, x1),
        yt,
        sx,
        sy,
        x0,
        x1,
        y0,
        y1,
        xlabel,
        ylabel + (" (log scale)" if log else ""),
        width,
        height,
        m,
        ylab,
    )
    for k, (name, a) in enumerate(series):
        color = _PALETTE[k % len(_PALETTE)]
        out += _series_marks(name, a, color, lambda x, y: (sx(x), sy(fy(y))), log)
        ly = height - legend_h + 14 + 18 * k
        lx = m["left"]
        out.append(
            f'<line x1="{lx}" y1="{ly - 4}" x2="{lx + 18}" y2="{ly - 4}" stroke="{color}" stroke-width="2"/>'
            f'<text x="{lx + 24}" y="{ly}">{html.escape(name)}</text>'
        )
    out.append("</svg>")
    return "".join(out)


def _log_ticks(y0: float, y1: float) -> tuple[list[float], list[str]]:
    """Ticks of a log axis (y0..y1 in decades): each whole decade, or nice ticks within less than two."""
    yt = [float(k) for k in range(math.ceil(y0), math.floor(y1) + 1)]
    if len(yt) < 2:
        yt = _nice_ticks(y0, y1)
    return yt, [f"1e{int(t)}" if float(t).is_integer() else fmt(10**t) for t in yt]


def _series_marks(name: str, a: np.ndarray, color: str, at, log: bool) -> list[str]:
    """One series' polylines (a non-finite value, or one not positive on a log axis, breaks the line
    instead of being bridged) and, for a sparse series (validation), a marker per point so single points
    show; `at(x, y)` is a point's place on the chart."""
    out = []
    ok = np.isfinite(a).all(axis=1) & (a[:, 1] > 0 if log else True)
    for run in np.split(np.arange(len(a)), np.flatnonzero(~ok)):
        run = run[ok[run]]
        if len(run) >= 2:
            pts = " ".join("{:.1f},{:.1f}".format(*at(a[i, 0], a[i, 1])) for i in run)
            out.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.6" points="{pts}"/>')
    if ok.sum() <= 60:
        for i in np.flatnonzero(ok):
            cx, cy = at(a[i, 0], a[i, 1])
            out.append(
                f'<circle cx="{cx:.1f}" cy="{cy:.1f}" r="2.6" fill="{color}">'
                f"<title>{html.escape(name)} step {fmt(a[i, 0])}: {fmt(a[i, 1])}</title></circle>"
            )
    return out


def _svg_axes(xt, yt, sx, sy, x0, x1, y0, y1, xlabel, ylabel, width, height, m, ylabels=None) -> list[str]:
    out = []
    left, right = m["left"], width - m["right"]
    top, bottom = m["top"], height - m["bottom"]
    for t in xt:
        if x0 <= t <= x1:
            x = sx(t)
            out.append(
                f'<line class="grid" x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{bottom}"/>'
                f'<text x="{x:.1f}" y="{bottom + 15}" text-anchor="middle">{fmt(t)}</text>'
            )
    for i, t in enumerate(yt):
        if y0 <= t <= y1:
            y = sy(t)
            lab = ylabels[i] if ylabels else fmt(t)
            out.append(
                f'<line class="grid" x1="{left}" y1="{y:.1f}" x2="{right}" y2="{y:.1f}"/>'
                f'<text x="{left - 6}" y="{y + 4:.1f}" text-anchor="end">{lab}</text>'
            )
    out.append(f'<rect class="axis" x="{left}" y="{top}" width="{right - left}" height="{bottom - top}" fill="none"/>')
    out.append(
        f'<text x="{(left + right) / 2:.1f}" y="{bottom + 36}" text-anchor="middle">{html.escape(xlabel)}</text>'
    )
    out.append(
        f'<text transform="translate(14,{(top + bottom) / 2:.1f}) rotate(-90)" text-anchor="middle">'
        f"{html.escape(ylabel)}</text>"
    )
    return out
