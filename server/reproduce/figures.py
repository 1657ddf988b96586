"""The paper's Fig. 4-8 redrawn from a results object (experiments.aggregate), and Fig. 4
at the console's step in both human-caused modes.

matplotlib's object API with the Agg canvas: no pyplot state, no display needed, safe
in worker processes and tests. Steps are numbered from 1 as in the paper; forces in mN,
joints in mm, angles in rad. Bands are the min-max range over the repeats and lines
their mean, as in the paper's Fig. 4 ("the fluctuation range of 10 test results").
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import rc_context
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

# Blue for the traditional fixed RCM and red for online adjusting, as in the paper.
COLOURS = {"fixed": "tab:blue", "adaptive": "tab:red", "airs": "tab:green",
           "airs-literal": "tab:purple"}
LABELS = {"fixed": "fixed RCM (traditional)", "adaptive": "online RCM adjusting",
          "airs": "AIRS (C = 100 %, stall reading)",
          "airs-literal": "AIRS, Eq. 27 read literally"}
STYLE = {"font.size": 12, "axes.titlesize": 13, "axes.labelsize": 12, "legend.fontsize": 10,
         "xtick.labelsize": 11, "ytick.labelsize": 11, "axes.grid": True,
         "grid.alpha": 0.3, "savefig.dpi": 110}
FIGURE_NAMES = ("fig4.png", "fig4_steps.png", "fig5.png", "fig6.png", "fig7.png", "fig8.png")
# Fig. 4 at both steps and Fig. 8: the paper's human-caused module and rcm-shift.
MODE_COLOURS = {"fixed": "tab:blue", "adaptive": "tab:red", "rcm-shift": "tab:orange"}
MODE_LABELS = {"fixed": "fixed RCM", "adaptive": "online adjusting (paper, Eq. 3)",
               "rcm-shift": "online adjusting, rcm-shift (not the paper's)"}


def _steps(length: int) -> np.ndarray:
    return np.arange(1, length + 1)


def _plot_band(ax: Axes, stats: dict[str, Sequence[float]], colour: str, label: str,
               linestyle: str = "-") -> None:
    """Mean line and min-max band of one signal over steps."""
    steps = _steps(len(stats["mean"]))
    ax.fill_between(steps, stats["min"], stats["max"], color=colour, alpha=0.22,
                    linewidth=0)
    ax.plot(steps, stats["mean"], color=colour, linestyle=linestyle, linewidth=1.8,
            label=label)


def _mark_rotation(ax: Axes, rotation: dict[str, Any], label: bool) -> None:
    ax.axvspan(rotation["first_step"] - 0.5, rotation["last_step"] + 0.5, color="0.5",
               alpha=0.15, linewidth=0,
               label=f"eye rotated {np.degrees(rotation['angle_rad']):.0f} deg"
               if label else None)


def _repeats_note(results: dict[str, Any]) -> str:
    repeats = results["meta"]["repeats"]
    if repeats == 1:
        return "one run (seed 0)"
    return (f"mean of {repeats} repeats (seeds 0-{repeats - 1}); "
            "band: min-max over the repeats")


def _save(figure: Figure, path: Path) -> Path:
    FigureCanvasAgg(figure)
    figure.savefig(path)
    return path


def draw_fig4(results: dict[str, Any], path: Path) -> Path:
    """Fig. 4: |tau| and tau_a, tau_b, tau_c over steps, fixed vs adaptive."""
    block = results["fig4"]
    with rc_context(STYLE):
        figure = Figure(figsize=(12, 8), layout="constrained")
        axes = figure.subplots(2, 2, sharex=True)
        panels = (("force_norm_mN", "(a) force magnitude |τ|"),
                  ("force_a_mN", "(b) τ_a (sensor frame)"),
                  ("force_b_mN", "(c) τ_b (sensor frame)"),
                  ("force_c_mN", "(d) τ_c (sensor frame)"))
        for index, (ax, (key, title)) in enumerate(zip(axes.flat, panels, strict=True)):
            _mark_rotation(ax, block["eye_rotation"], label=index == 0)
            for strategy in ("fixed", "adaptive"):
                _plot_band(ax, block["strategies"][strategy][key], COLOURS[strategy],
                           LABELS[strategy])
            ax.set_title(title)
            ax.set_ylabel("force (mN)")
        for ax in axes[1]:
            ax.set_xlabel("step (0.1 s each)" if block["step_s"] == 0.1
                          else f"step ({block['step_s']:g} s each)")
        axes[0, 0].legend(loc="upper left")
        figure.suptitle(f"Fig. 4: trocar force, master-slave on the phantom "
                        f"({block['scenario']})\n{_repeats_note(results)}")
        return _save(figure, path)


def draw_fig4_steps(results: dict[str, Any], path: Path) -> Path:
    """Fig. 4(a) at the paper's step and at the console's, in both human-caused modes:
    |tau| over time with beta + c."""
    block = results["fig4_steps"]
    with rc_context(STYLE):
        figure = Figure(figsize=(14, 5), layout="constrained")
        axes = figure.subplots(1, len(block["steps"]), sharey=True, squeeze=False)[0]
        for ax, step in zip(axes, block["steps"], strict=True):
            t_s = np.asarray(step["t_s"])
            ax.axvspan(*step["rotation_s"], color="0.5", alpha=0.15, linewidth=0,
                       label="eye rotation")
            ax.axhline(step["recovery_threshold_mN"], color="0.3", linestyle="--",
                       linewidth=1, label="β + c")
            for label, stats in step["configs"].items():
                force = stats["force_norm_mN"]
                ax.fill_between(t_s, force["min"], force["max"], color=MODE_COLOURS[label],
                                alpha=0.18, linewidth=0)
                ax.plot(t_s, force["mean"], color=MODE_COLOURS[label], linewidth=1.6,
                        label=MODE_LABELS[label])
            ax.set_title(f"step {step['step_s']:g} s")
            ax.set_xlabel("time (s)")
        axes[0].set_ylabel("force |τ| (mN)")
        axes[0].legend(loc="upper left", fontsize=9)
        figure.suptitle(f"Fig. 4(a) at two steps, both human-caused modes "
                        f"({block['scenario']})\n{_repeats_note(results)}")
        return _save(figure, path)


def draw_fig8(results: dict[str, Any], path: Path) -> Path:
    """Fig. 8: the tool's projections on the XZ plane (microscope 1) and the YZ plane
    (microscope 2) over the master-slave run, every fifth step, shaded by time; the
    trocar's centre as a line."""
    block = results["fig8"]
    configs = block["configs"]
    with rc_context(STYLE):
        figure = Figure(figsize=(4.5 * len(configs), 8), layout="constrained")
        axes = figure.subplots(2, len(configs), squeeze=False)
        for column, (label, geometry) in enumerate(configs.items()):
            a_mm, tip_mm = np.asarray(geometry["gimbal_a_mm"]), np.asarray(geometry["tip_mm"])
            trocar_mm = np.asarray(geometry["trocar_mm"])
            shades = np.linspace(0.25, 1.0, len(a_mm))
            for row, (axis, plane) in enumerate(((0, "XZ (microscope 1)"),
                                                 (1, "YZ (microscope 2)"))):
                ax = axes[row, column]
                for index in range(0, len(a_mm), 5):
                    ax.plot([a_mm[index, axis], tip_mm[index, axis]],
                            [a_mm[index, 2], tip_mm[index, 2]], color=MODE_COLOURS[label],
                            alpha=float(shades[index]), linewidth=0.8)
                ax.plot(trocar_mm[:, axis], trocar_mm[:, 2], color="tab:green",
                        linewidth=2.0, label="trocar centre")
                ax.set_title(f"{MODE_LABELS[label]}\n{plane}", fontsize=10)
                ax.set_xlabel(f"{'xy'[axis]} (mm)")
                ax.set_ylabel("z (mm)")
                ax.set_aspect("equal", adjustable="datalim")
        axes[0, 0].legend(loc="lower left", fontsize=9)
        figure.suptitle(f"Fig. 8: the tool seen by the two microscopes, every fifth step, "
                        f"darker later ({block['scenario']}, seed {block['seed']})")
        return _save(figure, path)


def draw_fig5(results: dict[str, Any], path: Path) -> Path:
    """Fig. 5: the master signal, joints q1..q5 and RCM angles theta1, theta2."""
    block = results["fig5"]
    rotation = results["fig4"]["eye_rotation"]
    with rc_context(STYLE):
        figure = Figure(figsize=(16, 8), layout="constrained")
        axes = figure.subplots(2, 4, sharex=True)
        master_ax = axes[0, 0]
        steps = _steps(len(block["master"]["theta1_rad_s"]))
        master_ax.step(steps, block["master"]["theta1_rad_s"], where="post",
                       color="tab:blue", linestyle="--", label="θ̇1 (rad/s)")
        master_ax.step(steps, block["master"]["theta2_rad_s"], where="post",
                       color="tab:red", label="θ̇2 (rad/s)")
        master_ax.set_ylabel("rotation rate (rad/s)")
        insertion_ax = master_ax.twinx()
        insertion_ax.grid(False)
        insertion_ax.step(steps, block["master"]["insertion_mm_s"], where="post",
                          color="black", linestyle=":", label="insertion (mm/s)")
        insertion_ax.set_ylabel("insertion rate (mm/s)")
        # Room above the signals for the legend of both axes.
        for ax in (master_ax, insertion_ax):
            low, high = ax.get_ylim()
            ax.set_ylim(low, high + 0.8 * (high - low))
        handles = master_ax.get_legend_handles_labels()
        more = insertion_ax.get_legend_handles_labels()
        master_ax.legend(handles[0] + more[0], handles[1] + more[1], loc="upper center",
                         ncol=2, fontsize=9)
        master_ax.set_title("(a) master signal")
        panels = [(f"q{j}_mm", f"({'bcdef'[j - 1]}) joint q{j}", "q (mm)") for j in range(1, 6)]
        panels += [("theta1_rad", "(g) RCM angle θ1", "θ1 (rad)"),
                   ("theta2_rad", "(h) RCM angle θ2", "θ2 (rad)")]
        for index, (ax, (key, title, unit)) in enumerate(
                zip(axes.flat[1:], panels, strict=True)):
            _mark_rotation(ax, rotation, label=index == 0)
            for strategy in ("fixed", "adaptive"):
                _plot_band(ax, block["strategies"][strategy][key], COLOURS[strategy],
                           LABELS[strategy])
            ax.set_title(title)
            ax.set_ylabel(unit)
        for ax in axes[1]:
            ax.set_xlabel("step")
        axes[0, 1].legend(loc="best")
        figure.suptitle(f"Fig. 5: joint trajectories and RCM angles ({block['scenario']})\n"
                        f"{_repeats_note(results)}")
        return _save(figure, path)


def draw_fig6(results: dict[str, Any], path: Path) -> Path:
    """Fig. 6: mean force vs beta, one line per l_r, error bars = repeat min-max."""
    rows = results["fig6"]
    fixed = results["fig6_fixed"]
    rates = sorted({r["l_r"] for r in rows})
    betas = sorted({r["beta_mN"] for r in rows})
    # Shift each l_r's points a little sideways so the error bars do not hide each other.
    width = (betas[-1] - betas[0]) / 60 if len(betas) > 1 else 1.0
    with rc_context(STYLE):
        figure = Figure(figsize=(9, 6), layout="constrained")
        ax = figure.subplots()
        # Scale to the adjusted runs; a fixed-RCM level far above them would flatten
        # every line, so it is then named in the legend instead of drawn.
        top = 1.15 * max(r["max_force_mN"] for r in rows)
        fixed_label = f"fixed RCM (any β): {fixed['mean_force_mN']:.0f} mN"
        if fixed["mean_force_mN"] <= 2 * top:
            top = max(top, 1.05 * fixed["max_force_mN"])
            ax.axhspan(fixed["min_force_mN"], fixed["max_force_mN"], color=COLOURS["fixed"],
                       alpha=0.15, linewidth=0)
        else:
            fixed_label += ", above this scale"
        ax.axhline(fixed["mean_force_mN"], color=COLOURS["fixed"], linestyle="--",
                   label=fixed_label)
        for index, l_r in enumerate(rates):
            line = sorted((r for r in rows if r["l_r"] == l_r), key=lambda r: r["beta_mN"])
            x = np.array([r["beta_mN"] for r in line]) + (index - (len(rates) - 1) / 2) * width
            mean = np.array([r["mean_force_mN"] for r in line])
            below = mean - np.array([r["min_force_mN"] for r in line])
            above = np.array([r["max_force_mN"] for r in line]) - mean
            ax.errorbar(x, mean, yerr=[below, above], marker="o", capsize=4, linewidth=1.8,
                        label=f"$l_r$ = {l_r:g}")
        ax.set_xticks(betas)
        ax.set_xlabel("force threshold β (mN)")
        ax.set_ylabel("mean force |τ| over the sweep (mN)")
        ax.set_ylim(0, top)
        ax.legend(loc="upper left")
        ax.set_title("Fig. 6: learning parameters on the phantom sweep\n"
                     f"{_repeats_note(results).replace('band', 'error bars')}",
                     fontsize=12)
        return _save(figure, path)


def draw_fig7(results: dict[str, Any], path: Path) -> Path:
    """Fig. 7: porcine |tau| over steps, (a) fixed vs adaptive, (b) fixed vs AIRS."""
    block = results["fig7"]["strategies"]
    rows = {r["strategy"]: r for r in results["table1"]}
    with rc_context(STYLE):
        figure = Figure(figsize=(14, 5.5), layout="constrained")
        axes = figure.subplots(1, 2, sharey=True)
        top = max(max(block[label]["force_norm_mN"]["max"]) for label in block)
        for ax, compared, title in ((axes[0], ("adaptive",), "(a) online RCM adjusting"),
                                    (axes[1], ("airs", "airs-literal"), "(b) AIRS")):
            _plot_band(ax, block["fixed"]["force_norm_mN"], COLOURS["fixed"],
                       LABELS["fixed"])
            for strategy in compared:
                change = -rows[strategy]["force_reduction_pct"]
                _plot_band(ax, block[strategy]["force_norm_mN"], COLOURS[strategy],
                           f"{LABELS[strategy]}: mean force {change:+.0f} %",
                           linestyle=":" if strategy == "airs-literal" else "-")
            ax.set_title(title)
            ax.set_xlabel("step")
            ax.legend(loc="upper right")
        # Headroom so that the legends sit above the traces.
        axes[0].set_ylim(0, 1.4 * top)
        axes[0].set_ylabel("force |τ| (mN)")
        figure.suptitle(f"Fig. 7: ex-vivo porcine eye sweep ({results['fig7']['scenario']})\n"
                        f"{_repeats_note(results)}")
        return _save(figure, path)


def write_figures(results: dict[str, Any], out_dir: Path) -> list[Path]:
    """Draw FIGURE_NAMES into out_dir; returns their paths."""
    drawers = (draw_fig4, draw_fig4_steps, draw_fig5, draw_fig6, draw_fig7, draw_fig8)
    return [draw(results, out_dir / name)
            for draw, name in zip(drawers, FIGURE_NAMES, strict=True)]
