"""Fig. 14 of the paper: the Appendix B indices J and kappa (eq B.4) of K_mest and K_md over the in-plane workspace.

`plot_fig14(indices, path)` draws the dict of `umm_engine.model.stiffness.workspace_indices` as four maps over
(p_mx, p_my): J_mest, J_md (top), kappa_mest, kappa_md (bottom), log-coloured on one scale per row (the indices
span decades), NaN (outside the cable workspace) and zero (K_md at the centre) blank, the paper's positions
POS1/POS2 and the centre marked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from umm_cli.plots import save_figure

_PANELS = (
    ("J_mest", "(a) J_mest = lambda' lambda of K_mest"),
    ("J_md", "(a) J_md of K_md(p_mx, p_my)"),
    ("kappa_mest", "(b) kappa_mest"),
    ("kappa_md", "(b) kappa_md"),
)


def plot_fig14(indices: dict[str, object], path: str | Path) -> Path:
    """Write the four maps of `indices` (from `workspace_indices`) as a PNG at path; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    xs, ys = np.asarray(indices["p_mx"], dtype=float), np.asarray(indices["p_my"], dtype=float)
    if xs.size < 2 or ys.size < 2:
        raise ValueError(f"indices: a {ys.size} x {xs.size} grid; a map needs at least 2 x 2 points")
    fig, axes = plt.subplots(2, 2, figsize=(13, 6.5), sharex=True, sharey=True)
    for row, pair in zip(axes, (_PANELS[:2], _PANELS[2:]), strict=True):
        maps = [np.asarray(indices[key], dtype=float) for key, _ in pair]
        positive = np.concatenate([z[np.isfinite(z) & (z > 0)] for z in maps])
        # one colour scale per row: K_mest's index beside K_md's, as the figure compares them
        norm = LogNorm(vmin=float(positive.min()), vmax=float(positive.max())) if positive.size else None
        for ax, (key, title), z in zip(row, pair, maps, strict=True):
            finite = z[np.isfinite(z)]
            if norm is not None:
                mesh = ax.pcolormesh(xs, ys, np.where(z > 0, z, np.nan), norm=norm, shading="nearest", cmap="viridis")
                fig.colorbar(mesh, ax=ax, label=key)
                levels = np.geomspace(norm.vmin, norm.vmax, 10)[1:-1]
                ax.contour(xs, ys, np.where(z > 0, z, np.nan), levels=levels, colors="w", linewidths=0.5, alpha=0.7)
            if finite.size:
                title = f"{title}: {finite.min():.3g} .. {finite.max():.3g}"
            ax.set_title(title, fontsize=9)
            for name, (px, py) in dict(indices.get("positions", {})).items():
                ax.plot(px, py, marker="x" if name == "centre" else "o", color="r", ms=5)
                offset = (5, 3) if name == "centre" else (-30, 3 if py >= 0 else -9)
                ax.annotate(name, (px, py), textcoords="offset points", xytext=offset, fontsize=7, color="r")
            ax.set_aspect("equal")
    for ax in axes[-1]:
        ax.set_xlabel("p_mx [m]")
    for ax in axes[:, 0]:
        ax.set_ylabel("p_my [m]")
    fig.suptitle(
        "Appendix B performance indices (eq B.4) over the in-plane workspace (cf. the paper's Fig. 14); "
        "blank: outside the cable workspace",
        fontsize=10,
    )
    fig.tight_layout()
    return save_figure(fig, path, plt)
