"""PNG figures of simulation runs, after the paper's Figs. 6-12 (matplotlib, Agg backend).

Each scenario file names its figure kinds; ``write_figures`` draws them into a directory.
"""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from shared.sim.simulation import Scenario, SimulationResult  # noqa: E402

COLOURS = {"robust": "tab:blue", "id_pid": "tab:orange", "classical": "tab:red"}
LABELS = {"robust": "robust (proposed)", "id_pid": "ID-PID (standard)", "classical": "classical robust"}
DPI = 110
DRAW_ORDER = {"id_pid": 0, "classical": 1, "robust": 2}  # the proposed controller on top
TITLES = {"error_norms": "tracking-error norm per assembly (cf. paper Fig. 6)",
          "joint_errors": "joint tracking errors (cf. paper Figs. 7, 11)",
          "error_norm": "tracking-error norm (cf. paper Fig. 8)",
          "tuning": "max PSD_m per tuner batch and κ_C (cf. paper Fig. 9)",
          "torques": "commanded torques (cf. paper Fig. 10)",
          "torques_kappa": "torques of joints 1, 3 and κ_C, robust controller (cf. paper Fig. 12)"}


def _ordered(results: list[SimulationResult]) -> list[SimulationResult]:
    return sorted(results, key=lambda r: DRAW_ORDER[r.controller])


def _mark_disturbance(ax, result: SimulationResult) -> None:
    if result.disturbance_start_s < result.duration_s:
        ax.axvline(result.disturbance_start_s, color="k", ls=":", lw=1)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def error_norms(results: list[SimulationResult], title: str):
    """Fig. 6: the joint-error norm over time, one panel per assembly."""
    assemblies = list(dict.fromkeys(r.assembly for r in results))
    cols = min(3, len(assemblies))
    rows = math.ceil(len(assemblies) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.0 * rows), sharex=True, squeeze=False)
    for ax, name in zip(axes.flat, assemblies):
        for r in _ordered(results):
            if r.assembly == name:
                ax.plot(r.t, r.error_norm, lw=0.8, color=COLOURS[r.controller], label=LABELS[r.controller])
        ax.set_title(name)
        ax.set_ylabel("‖e‖ [rad]")
        ax.grid(alpha=0.3)
    return _finish_grid(fig, axes, len(assemblies), title)


def _finish_grid(fig, axes, used: int, title: str):
    """Hide the unused panels of a grid, label the bottom row's time axes, legend and title."""
    for ax in axes.flat[used:]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _per_joint(results: list[SimulationResult], title: str, series: str, ylabel: str, lw: float,
               disturbance: bool):
    """One panel per joint of ``series`` (an (k, n) field of the results), controllers overlaid."""
    n = len(results[0].joint_names)
    cols = 2
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(11, 2.2 * rows), sharex=True, squeeze=False)
    for i, ax in enumerate(axes.flat[:n]):
        for r in _ordered(results):
            ax.plot(r.t, getattr(r, series)[:, i], lw=lw, color=COLOURS[r.controller], label=LABELS[r.controller])
        if disturbance:
            _mark_disturbance(ax, results[0])
        ax.set_ylabel(ylabel.format(i + 1))
        ax.set_title(f"joint {i + 1} ({results[0].joint_names[i]})", fontsize=9)
        ax.grid(alpha=0.3)
    return _finish_grid(fig, axes, n, title)


def joint_errors(results: list[SimulationResult], title: str):
    """Figs. 7 and 11: each joint's tracking error, controllers overlaid."""
    return _per_joint(results, title, "e", "e{} [rad]", 0.7, disturbance=True)


def error_norm(results: list[SimulationResult], title: str):
    """Fig. 8: the norm of the tracking error, controllers overlaid (log scale)."""
    fig, ax = plt.subplots(figsize=(9, 3.6))
    for r in _ordered(results):
        ax.semilogy(r.t, r.error_norm, lw=0.8, color=COLOURS[r.controller], label=LABELS[r.controller])
    _mark_disturbance(ax, results[0])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("‖e‖ [rad]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def tuning(results: list[SimulationResult], title: str):
    """Fig. 9: max PSD_m of each tuner batch with the band, and kappa_C with 1 + ‖rho‖."""
    r = next(r for r in results if r.controller == "robust")
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    top.semilogy(r.tuner_t, r.psd_max, ".-", ms=3, lw=0.7, color=COLOURS["robust"], label="max PSD_m")
    lo, hi = r.psd_band
    top.axhspan(lo, hi, color="0.85", zorder=0, label="band [PSD_min, PSD_max]")
    for level in (lo, hi):
        top.axhline(level, color="k", ls="--", lw=0.8)
    top.set_ylabel("max PSD_m [N² m² / Hz]")
    top.grid(alpha=0.3, which="both")
    top.legend(fontsize=8, loc="lower right")
    bottom.plot(r.t, r.kappa_c, color=COLOURS["robust"], label="κ_C (tuner)")
    bottom.plot(r.t, 1.0 + r.rho_norm, color="tab:green", lw=0.6, label="1 + ‖ρ‖")
    if r.rho10_norm is not None:
        bottom.plot(r.t, 1.0 + r.rho10_norm, color="tab:purple", lw=0.6, label="1 + ‖ρ×10‖ (model errors ×10)")
    _mark_disturbance(top, r)
    _mark_disturbance(bottom, r)
    bottom.set_xlabel("t [s]")
    bottom.set_ylabel("gain")
    bottom.grid(alpha=0.3)
    bottom.legend(fontsize=8)
    top.set_title(title)
    fig.tight_layout()
    return fig


def torques(results: list[SimulationResult], title: str):
    """Fig. 10: each joint's commanded torque, controllers overlaid."""
    return _per_joint(results, title, "tau", "τ{} [N m]", 0.5, disturbance=False)


def torques_kappa(results: list[SimulationResult], title: str, joints=(0, 2)):
    """Fig. 12: the robust controller's torque on joints 1 and 3 and its kappa_C."""
    r = next(r for r in results if r.controller == "robust")
    fig, axes = plt.subplots(len(joints) + 1, 1, figsize=(9, 2.4 * (len(joints) + 1)), sharex=True)
    for ax, i in zip(axes, joints):
        ax.plot(r.t, r.tau[:, i], lw=0.5, color=COLOURS["robust"])
        ax.set_ylabel(f"τ{i + 1} [N m]")
        ax.grid(alpha=0.3)
    axes[-1].plot(r.t, r.kappa_c, color=COLOURS["robust"], label="κ_C")
    axes[-1].plot(r.t, 1.0 + r.rho_norm, color="tab:green", lw=0.6, label="1 + ‖ρ‖")
    axes[-1].set_ylabel("gain")
    axes[-1].set_xlabel("t [s]")
    axes[-1].grid(alpha=0.3)
    axes[-1].legend(fontsize=8)
    axes[0].set_title(title)
    fig.tight_layout()
    return fig


def monte_carlo(curves, title: str):
    """Fig. 3: the running maximum of lambda_max(M0(q)) of each Monte Carlo run (rows of ``curves``)
    against the sample count; grey between the 10th and 90th percentile over the runs."""
    count = np.arange(1, curves.shape[1] + 1)
    fig, ax = plt.subplots(figsize=(9, 3.6))
    lo, mid, hi = np.percentile(curves, (10, 50, 90), axis=0)
    ax.fill_between(count, lo, hi, color="0.8", label="10th-90th percentile")
    ax.plot(count, mid, color=COLOURS["robust"], lw=1.0, label="median")
    ax.plot(count, curves.min(axis=0), color="k", lw=0.6, ls=":", label="min / max over the runs")
    ax.plot(count, curves.max(axis=0), color="k", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("random configurations")
    ax.set_ylabel("max λ_M(M0(q)) [kg m²]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title)
    fig.tight_layout()
    return fig


def write_monte_carlo(curves, name: str, out_dir: Path) -> Path:
    """Fig. 3 as ``<out_dir>/fig3-monte-carlo.png``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    title = f"{name}: {curves.shape[0]} Monte Carlo runs of {curves.shape[1]:,} configurations (cf. paper Fig. 3)"
    return _save(monte_carlo(curves, title), out_dir / "fig3-monte-carlo.png")


FIGURES = {"error_norms": error_norms, "joint_errors": joint_errors, "error_norm": error_norm,
           "tuning": tuning, "torques": torques, "torques_kappa": torques_kappa}


def write_figures(scenario: Scenario, results: list[SimulationResult], out_dir: Path) -> list[Path]:
    """The scenario's figures as ``<out_dir>/<scenario>-<kind>.png``; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for kind in scenario.figures:
        fig = FIGURES[kind](results, f"{scenario.name}: {TITLES[kind]}")
        paths.append(_save(fig, out_dir / f"{scenario.name}-{kind}.png"))
    return paths
