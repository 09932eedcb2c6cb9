"""PNG figures of runs, laid out like the paper's Figs. 6-7 (states, tracking, inputs, end effector)."""

from __future__ import annotations

from pathlib import Path

from umm_engine.sim.run import Run

_PANELS = (
    ("p_mz", "p_mz [mm]", 1e3, None),
    ("alpha_m", "alpha_m [deg]", 57.29577951308232, None),
    ("beta_m", "beta_m [deg]", 57.29577951308232, None),
    ("p_s", "p_s [m]", 1.0, "p_s_ref"),
    ("theta_p1", "theta_p1 [deg]", 57.29577951308232, "theta_p1_ref"),
    ("theta_p2", "theta_p2 [deg]", 57.29577951308232, "theta_p2_ref"),
    ("tau_p1", "tau_p1 [N m]", 1.0, None),
    ("tau_p2", "tau_p2 [N m]", 1.0, None),
    ("f_s", "f_s [N]", 1.0, None),
    ("x_e", "x_e [mm]", 1e3, None),
    ("y_e", "y_e [mm]", 1e3, None),
    ("z_e", "z_e [mm]", 1e3, None),
)


def plot_runs(runs: dict[str, Run], path: str | Path, title: str = "") -> Path:
    """One figure, 4 x 3 panels, every run overlaid (label = dict key); written as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 3, figsize=(14, 11), sharex=True)
    for ax, (name, label, scale, ref) in zip(axes.flat, _PANELS, strict=True):
        for i, (run_label, run) in enumerate(runs.items()):
            color = f"C{i}"
            ax.plot(run.t, run.signal(name) * scale, color=color, lw=1.1, label=run_label)
            if ref is not None:
                ax.plot(run.t, run.signal(ref) * scale, color=color, lw=0.8, ls="--")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title + "   (dashed: references)")
    fig.tight_layout()
    return save_figure(fig, path, plt)


def save_figure(fig, path: str | Path, plt) -> Path:
    """Write `fig` as a PNG at `path` (folders made), close it; the one way every `umm` figure is saved."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
