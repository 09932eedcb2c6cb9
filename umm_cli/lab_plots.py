"""PNG figures of the model lab: model vs measurement, the ledger's falling error, the diagnosis, the discovery,
the drift of fitted parameters over a robot's versions.

All draw with matplotlib's Agg backend (no display needed), create the target's directory and
return the path written. Lengths are drawn in mm and angles in degrees (the data are in m and rad).
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from umm_cli.plots import save_figure
from umm_engine.lab.compare import CHANNEL_UNITS, CompareReport

_DISPLAY = {"m": (1e3, "mm"), "rad": (180.0 / math.pi, "deg"), "m/s": (1e3, "mm/s")}


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _display(channel: str) -> tuple[float, str]:
    """Scale from SI to the drawn unit, and that unit's name."""
    unit = CHANNEL_UNITS.get(channel, "")
    return _DISPLAY.get(unit, (1.0, unit))


def plot_compare(
    t: np.ndarray,
    measured: Mapping[str, np.ndarray],
    predicted: Mapping[str, np.ndarray],
    report: CompareReport,
    path: str | Path,
    title: str = "",
) -> Path:
    """One row per channel of the report: measured vs model, residual (worst windows shaded), residual PSD.

    The PSD panel marks the model's modes (dotted grey lines, `report.modes_hz`) and the residual's
    peak (red triangle) with the nearest mode's distance in the legend.
    """
    plt = _pyplot()
    t = np.asarray(t, dtype=float)
    names = [k for k in report.channels if k in measured and k in predicted]
    if not names:
        raise ValueError(f"plot_compare: no channel of the report {list(report.channels)} in the data")
    fig, axes = plt.subplots(
        len(names),
        3,
        figsize=(16, 2.5 * len(names) + 1.2),
        squeeze=False,
        gridspec_kw={"width_ratios": [2.2, 2.2, 1.3]},
    )
    for row, name in zip(axes, names, strict=True):
        ch = report.channels[name]
        scale, unit = _display(name)
        y = np.asarray(measured[name], dtype=float) * scale
        yh = np.asarray(predicted[name], dtype=float) * scale
        ax = row[0]
        ax.plot(t, y, color="k", lw=0.9, label="measured")
        ax.plot(t, yh, color="C1", lw=0.9, alpha=0.9, label="model")
        ax.set_ylabel(f"{name} [{unit}]" if unit else name)
        ax.set_title(f"{name}: fit {ch.fit_percent:.1f} %, NRMSE {ch.nrmse:.3f}", fontsize=9)
        ax.legend(loc="upper right", fontsize=7)
        ax = row[1]
        ax.plot(t, y - yh, color="C3", lw=0.7)
        for i, w in enumerate(report.windows):
            ax.axvspan(
                w.start_s,
                w.end_s,
                color="C0",
                alpha=0.12 if w.channel != name else 0.25,
                lw=0,
                label="worst windows" if i == 0 else None,
            )
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_ylabel(f"residual [{unit}]" if unit else "residual")
        ax.set_title(
            f"residual y - y_hat: RMS {ch.rms * scale:.3g}, peak {ch.peak * scale:.3g} {unit}; "
            f"{ch.whiteness.verdict.split(';')[0]}",
            fontsize=9,
        )
        if report.windows:
            ax.legend(loc="upper right", fontsize=7)
        ax = row[2]
        s = ch.spectrum
        f, p = np.asarray(s.freqs), np.asarray(s.psd) * scale**2
        keep = f > 0
        if np.any(p[keep] > 0):
            ax.semilogy(f[keep], p[keep], color="C3", lw=0.8)
        else:
            ax.plot(f[keep], p[keep], color="C3", lw=0.8)
        for i, m in enumerate(report.modes_hz):
            ax.axvline(m, color="grey", ls=":", lw=1.0, label="model modes" if i == 0 else None)
        if math.isfinite(s.peak_hz):
            pk = float(np.interp(s.peak_hz, f, p))
            label = f"peak {s.peak_hz:.2f} Hz"
            if s.nearest_mode_hz is not None and s.mode_distance_percent is not None:
                label += f" (mode {s.nearest_mode_hz:.2f} Hz, {s.mode_distance_percent:.0f} % off)"
            ax.plot([s.peak_hz], [pk], "v", color="red", ms=6, label=label)
        ax.set_xlim(0, min(float(f[-1]) if f.size else 1.0, max(15.0, 1.5 * max(report.modes_hz, default=0.0))))
        ax.set_ylabel(f"PSD [{unit}²/Hz]" if unit else "PSD [1/Hz]")
        ax.set_title("residual spectrum (Welch)", fontsize=9)
        ax.legend(loc="upper right", fontsize=7)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    axes[-1, 2].set_xlabel("f [Hz]")
    head = f"mean NRMSE {report.mean_nrmse:.4f} (fit {report.mean_fit_percent:.1f} %)"
    fig.suptitle(f"{title}   {head}" if title else f"Model vs measurement: {head}")
    fig.tight_layout()
    return save_figure(fig, path, plt)


def _entry(e: object) -> dict[str, Any]:
    d = e.as_dict() if hasattr(e, "as_dict") else dict(e)  # type: ignore[call-overload]
    if "channel_nrmse" not in d:
        d["channel_nrmse"] = {k: 1.0 - v / 100.0 for k, v in (d.get("fit_percent") or {}).items() if v is not None}
    return d


def plot_ledger(
    history: Sequence[object],
    path: str | Path,
    title: str = "",
    noise_floor: float | None = None,
    effect_labels: Mapping[str, str] | None = None,
) -> Path:
    """The error falling version by version: mean NRMSE (thick) and each channel's (thin), log scale.

    history: `Ledger.history(dataset)` entries (or their `as_dict()`), in order. Each tick names the
    version and the effects it added to its parent (`effect_labels[name]` where given: a discovered effect's
    terms). noise_floor: an NRMSE to draw as a dashed line.
    """
    effect_labels = effect_labels or {}
    plt = _pyplot()
    entries = [_entry(e) for e in history]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(entries) + 3), 4.8))
    if not entries:
        ax.text(0.5, 0.5, "no evaluations in the ledger yet", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        fig.suptitle(title or "Model ledger")
        return save_figure(fig, path, plt)
    x = np.arange(len(entries))
    channels: list[str] = []
    for e in entries:
        channels += [k for k in e["channel_nrmse"] if k not in channels]
    values = [
        v
        for e in entries
        for v in [e.get("nrmse"), *e["channel_nrmse"].values()]
        if isinstance(v, int | float) and math.isfinite(v)
    ]
    log = bool(values) and min(values) > 0
    for i, ch in enumerate(channels):
        y = [e["channel_nrmse"].get(ch, math.nan) for e in entries]
        y = [v if isinstance(v, int | float) else math.nan for v in y]
        ax.plot(x, y, "o-", color=f"C{i % 10}", lw=1.0, ms=4, alpha=0.8, label=ch)
    mean = [e.get("nrmse") if isinstance(e.get("nrmse"), int | float) else math.nan for e in entries]
    ax.plot(x, mean, "s-", color="k", lw=2.4, ms=6, label="mean")
    for xi, m in zip(x, mean, strict=True):
        if math.isfinite(m):
            ax.annotate(f"{m:.3g}", (xi, m), textcoords="offset points", xytext=(0, 7), ha="center", fontsize=8)
    if noise_floor is not None and noise_floor > 0:
        ax.axhline(noise_floor, color="grey", ls="--", lw=1.0, label=f"noise floor {noise_floor:.3g}")
    effects = {e["version"]: list(e.get("effects") or []) for e in entries}
    labels = []
    for e in entries:
        before = effects.get(e.get("parent"), []) if e.get("parent") in effects else []
        added = [n for n in e.get("effects") or [] if n not in before]
        labels.append(e["version"] + "".join(f"\n+{effect_labels.get(n, n)}" for n in added))
    ax.set_xticks(x, labels, fontsize=8)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("model version (+ effects added to its parent)")
    ax.set_ylabel("NRMSE ||y - y_hat|| / ||y - mean(y)|| [-]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "Model ledger: error version by version")
    fig.tight_layout()
    return save_figure(fig, path, plt)


def plot_diagnosis(
    candidates: Sequence[Mapping[str, Any]], path: str | Path, title: str = "", baseline_nrmse: float | None = None
) -> Path:
    """Bar chart of each candidate effect's NRMSE improvement over the baseline, best at the top.

    candidates: dicts {effect, nrmse, improvement_percent, significant}. The baseline is the 0 % line;
    significant candidates are green, the others grey; each bar carries its NRMSE.
    """
    plt = _pyplot()
    from matplotlib.patches import Patch

    rows = sorted(candidates, key=lambda c: -(c.get("improvement_percent") or -math.inf))
    fig, ax = plt.subplots(figsize=(9, max(2.5, 0.45 * len(rows) + 1.6)))
    if not rows:
        ax.text(0.5, 0.5, "no candidates", ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        fig.suptitle(title or "Diagnosis")
        return save_figure(fig, path, plt)
    imp = [float(c.get("improvement_percent") or 0.0) for c in rows]
    y = np.arange(len(rows))[::-1]  # best at the top
    colors = ["C2" if c.get("significant") else "0.65" for c in rows]
    ax.barh(y, imp, color=colors, edgecolor="k", lw=0.5)
    ax.set_yticks(y, [str(c.get("effect")) for c in rows], fontsize=9)
    lo, hi = min(0.0, *imp), max(0.0, *imp)
    span = (hi - lo) or 1.0
    for yi, v, c in zip(y, imp, rows, strict=True):
        nr = c.get("nrmse")
        text = f"{v:.1f} %" + (f"  (NRMSE {nr:.3g})" if isinstance(nr, int | float) else "")
        ax.text(
            v + (0.01 * span if v >= 0 else -0.01 * span),
            yi,
            text,
            va="center",
            ha="left" if v >= 0 else "right",
            fontsize=8,
        )
    ax.set_xlim(lo - 0.05 * span - (0.35 * span if lo < 0 else 0), hi + 0.35 * span)
    base = "baseline" + (f" (NRMSE {baseline_nrmse:.3g})" if baseline_nrmse is not None else "")
    ax.axvline(0.0, color="k", lw=1.2)
    handles = [
        Patch(color="C2", label="significant"),
        Patch(color="0.65", label="not significant"),
        plt.Line2D([], [], color="k", lw=1.2, label=base),
    ]
    ax.legend(handles=handles, loc="lower right", fontsize=8)
    ax.set_xlabel("NRMSE improvement over the baseline [%]")
    ax.grid(alpha=0.3, axis="x")
    ax.set_title(title or "Diagnosis: which effect explains the residual")
    fig.tight_layout()
    return save_figure(fig, path, plt)


_FORCE_UNIT = {"p_mz": "N", "p_s": "N"}  #: generalised-force unit per row (angles: N m)


def plot_discovery(result: Any, path: str | Path, title: str = "") -> Path:
    """Per row: the residual generalised force, the accepted terms' part and what remains; per channel: the
    output error before and after the terms (a `umm_engine.lab.discover.Discovery`)."""
    from umm_engine.lab.terms import ROWS

    plt = _pyplot()
    series = result.series or {}
    t = np.asarray(series.get("t", []), dtype=float)
    before, after = series.get("error_before", {}), series.get("error_after", {})
    channels = list(before)
    R = series.get("R")
    rows = [r for r in ROWS if r in channels] if R is not None else []
    n = max(len(channels), 1)
    fig, axes = plt.subplots(n, 2 if rows else 1, figsize=(13 if rows else 8, 1.9 * n + 0.8), squeeze=False)
    for i, ch in enumerate(channels):
        ax = axes[i, -1]
        k, unit = _display(ch)
        ax.plot(t, k * before[ch], color="0.6", lw=0.7, label="before")
        ax.plot(t, k * after[ch], color="k", lw=0.7, label="after")
        ax.set_ylabel(f"{ch} error [{unit}]", fontsize=8)
        if i == 0:
            ax.set_title("output error (measured - model)", fontsize=9)
            ax.legend(fontsize=7, loc="upper right")
    for i, row in enumerate(rows):
        ax = axes[i, 0]
        j = ROWS.index(row)
        part = np.asarray(series["contribution"])[:, j]
        inner = slice(10, len(t) - 10)  # the smoother's extrapolated ends
        ax.plot(t[inner], R[inner, j], color="0.6", lw=0.7, label="residual force")
        if np.any(part):
            ax.plot(t[inner], part[inner], color="tab:blue", lw=0.9, label="accepted terms")
            ax.plot(t[inner], R[inner, j] - part[inner], color="k", lw=0.6, label="left")
        names = [f"{x.coefficient:.3g}*{x.expression}" for x in result.terms if x.row == row]
        ax.set_ylabel(f"{row} [{_FORCE_UNIT.get(row, 'N m')}]", fontsize=8)
        if names:
            ax.text(0.01, 0.9, ", ".join(names), transform=ax.transAxes, fontsize=7, va="top", color="tab:blue")
        if i == 0:
            ax.set_title("residual generalised force M(q)(ddq - ddq_model)", fontsize=9)
            ax.legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    message = textwrap.fill(result.message, 170)
    fig.suptitle(f"{title}\n{message}" if title else message, fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, plt)


def plot_drift(series: Sequence[Any], path: str | Path, title: str = "") -> Path:
    """Each fitted parameter over a robot's versions in time order (`umm_engine.lab.drift.drift`): one panel per
    parameter, +-1 sd error bars (the ledger's), the weighted trend line with its slope and significance."""
    plt = _pyplot()
    n = max(1, len(series))
    cols = 1 if n == 1 else 2
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.4 * cols, 3.2 * rows + 0.6), squeeze=False)
    if not series:
        axes[0, 0].text(0.5, 0.5, "no fitted parameters for this robot yet", ha="center", va="center")
        axes[0, 0].set_axis_off()
    for ax, s in zip(axes.flat, series, strict=False):
        x = np.array([p.x for p in s.points])
        y = np.array([p.value for p in s.points])
        sd = np.array([p.sd if p.sd is not None else np.nan for p in s.points])
        ax.errorbar(x, y, yerr=np.nan_to_num(sd), fmt="o", color="C0", ms=5, capsize=4, lw=1.2, label="fit +-1 sd")
        tr = s.trend
        if tr is not None:
            xs = np.linspace(x.min(), x.max(), 50)
            per = "version" if tr.per == "version" else "day"
            flag = "significant" if tr.significant else "not significant"
            label = f"trend {tr.slope:+.3g} +- {tr.sd:.2g} /{per} ({tr.z:.1f} sd, {flag})"
            ax.plot(xs, tr.intercept + tr.slope * xs, "-" if tr.significant else "--", color="C3", lw=1.4, label=label)
        if s.trend is None or s.trend.per == "version":
            ax.set_xticks(x, [p.version for p in s.points], fontsize=8)
            ax.set_xlabel("version (time order)")
        else:
            ax.set_xlabel("days since the robot's first version")
        ax.set_ylabel(f"{s.param} [{s.unit}]" if s.unit else s.param)
        ax.set_title(s.label, fontsize=10)
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    for ax in list(axes.flat)[len(series) :]:
        ax.set_axis_off()
    fig.suptitle(title or "Drift of the fitted parameters")
    fig.tight_layout()
    return save_figure(fig, path, plt)
