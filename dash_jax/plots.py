"""Matplotlib figures of simulation results, saved as PNG.

Figures are built as `matplotlib.figure.Figure` objects, not through pyplot, so drawing
needs no GUI backend and importing this module leaves the user's backend (a notebook's
inline one, say) as it was. Every function returns the path it saved to.
"""

from __future__ import annotations

import os

import numpy as np
from matplotlib.figure import Figure

from dash_jax import metrics, state


def _subplots(rows=1, figsize=(9, 4), sharex=True):
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(rows, 1, sharex=sharex)


def _position_velocity(ax_p, ax_v, t, x, reference=None):
    """Position (with the reference dashed, if given) and velocity panels of x [T, 15]."""
    for i, axis in enumerate("xyz"):
        ax_p.plot(t, x[:, i], label=axis)
        if reference is not None:
            ax_p.plot(t, reference[:, i], "--", lw=0.8, color=f"C{i}")
    ax_p.set_ylabel("position [m]" + (" (dashed: ref.)" if reference is not None else ""))
    ax_p.legend(loc="best")
    for i, axis in enumerate(("vx", "vy", "vz")):
        ax_v.plot(t, state.velocity(x)[:, i], label=axis)
    ax_v.set_ylabel("velocity [m/s]")
    ax_v.legend(loc="best")


def trajectory_figure(t, x, title, path, extra=None):
    """Position, attitude rates and leg of a state trajectory x: [T, 15]; saved to path.

    extra: optional list of (label, values [T]) drawn in a last panel.
    """
    x = np.asarray(x)
    rows = 3 + (1 if extra else 0)
    fig, ax = _subplots(rows, figsize=(8, 2.4 * rows))
    _position_velocity(ax[0], ax[1], t, x)
    ax[2].plot(t, state.leg(x) * 100)
    ax[2].set_ylabel("leg compression [cm]")
    if extra:
        for label, values in extra:
            ax[3].plot(t[: len(values)], values, label=label)
        ax[3].legend(loc="best")
    ax[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    return _save(fig, path)


def _contact_bands(ax, t, stance):
    """Shade the stance intervals of a boolean stance [T] trace."""
    stance = np.asarray(stance, bool)
    edges = np.flatnonzero(np.diff(np.r_[0, stance.astype(int), 0]))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(t[start], t[min(stop, len(t) - 1)], color="tab:green", alpha=0.15,
                   lw=0)


def scenario_figures(result, name, out_dir):
    """The four figures of a closed-loop run (a `sim.SimResult`), saved as PNG in
    out_dir: trajectory, thrust and effort, energy, contact/mode timeline. Returns the
    paths."""
    t, X = result.t, result.X
    stance = result.mode > 0
    paths = []

    fig, ax = _subplots(3, figsize=(9, 7.5))
    _position_velocity(ax[0], ax[1], t, X, result.reference)
    ax[2].plot(t, np.degrees(metrics.tilt(X)), label="tilt [deg]")
    ax[2].plot(t, state.leg(X) * 100, label="leg compression [cm]")
    ax[2].legend(loc="best")
    ax[-1].set_xlabel("time [s]")
    for a in ax:
        _contact_bands(a, t, stance)
    fig.suptitle(f"{name}: trajectory (green: stance)")
    paths.append(_save(fig, os.path.join(out_dir, f"{name}_trajectory.png")))

    fig, ax = _subplots(2, figsize=(9, 5))
    ax[0].plot(t, result.thrust, label="thrust T_p")
    ax[0].axhline(result.thrust_min, color="k", ls=":", label="T_min")
    ax[0].set_ylabel("thrust [N]")
    ax[0].legend(loc="best")
    ax[1].plot(t, _cumulative_effort(result))
    ax[1].set_ylabel("injected effort [N s]")
    ax[1].set_xlabel("time [s]")
    fig.suptitle(f"{name}: thrust and injected effort  int |T - T_min| dt")
    paths.append(_save(fig, os.path.join(out_dir, f"{name}_thrust.png")))

    fig, ax = _subplots(1, figsize=(9, 3.5))
    ax.plot(t, result.energy)
    _contact_bands(ax, t, stance)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mechanical energy [J]")
    fig.suptitle(f"{name}: mechanical energy (green: stance)")
    paths.append(_save(fig, os.path.join(out_dir, f"{name}_energy.png")))

    fig, ax = _subplots(2, figsize=(9, 4))
    ax[0].step(t, result.mode, where="post")
    ax[0].set_yticks([0, 1, 2], ["flight", "stick", "slide"])
    ax[0].set_ylabel("contact mode")
    ticks = np.arange(result.status.size) * result.mpc_dt
    ax[1].step(ticks, result.status, where="post")
    ax[1].set_ylabel("controller status")
    ax[1].set_xlabel("time [s]")
    fig.suptitle(f"{name}: contact timeline")
    paths.append(_save(fig, os.path.join(out_dir, f"{name}_contact.png")))
    return paths


def effort_comparison_figure(results, path):
    """Cumulative injected effort and energy of several runs {label: SimResult}."""
    fig, ax = _subplots(2, figsize=(9, 6))
    for label, r in results.items():
        ax[0].plot(r.t, _cumulative_effort(r), label=label)
        ax[1].plot(r.t, r.energy, label=label)
    ax[0].set_ylabel("injected effort [N s]")
    ax[1].set_ylabel("mechanical energy [J]")
    ax[1].set_xlabel("time [s]")
    ax[0].legend(loc="best")
    fig.suptitle("hopping vs hovering")
    return _save(fig, path)


def montecarlo_figure(rep, path, bins: int = 5):
    """Success rate against each drawn factor of a Monte Carlo report
    (`montecarlo.report`): trials binned by the factor's value, each bin's rate with its
    95 % interval; crashes as red ticks."""
    from dash_jax import montecarlo

    table = montecarlo.factor_table(rep)
    crashed = np.array([r["crashed"] for r in rep["results"]], bool)
    cols = 4
    rows = -(-len(table) // cols)
    fig = Figure(figsize=(3.2 * cols, 2.4 * rows))
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, (name, (values, success)) in zip(axes, table.items(), strict=False):
        lo, hi = float(np.min(values)), float(np.max(values))
        edges = np.linspace(lo, hi if hi > lo else lo + 1e-9, bins + 1)
        which = np.clip(np.digitize(values, edges) - 1, 0, bins - 1)
        centres, rates, errs = [], [], []
        for b in range(bins):
            sel = which == b
            if sel.any():
                low, high = montecarlo.wilson(int(success[sel].sum()), int(sel.sum()))
                rate = success[sel].mean()
                centres.append(0.5 * (edges[b] + edges[b + 1]))
                rates.append(rate)
                errs.append((rate - low, high - rate))
        ax.errorbar(centres, rates, yerr=np.array(errs).T, fmt="o-", ms=3)
        ax.plot(values[crashed], np.zeros(crashed.sum()), "|", color="tab:red")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(name, fontsize=9)
    for ax in axes[len(table):]:
        ax.set_visible(False)
    fig.suptitle(f"{rep['scenario']}: success rate {100 * rep['success_rate']:.1f} % of "
                 f"{rep['trials']} trials against each factor (red: crashes)")
    return _save(fig, path)


def prediction_error_figure(before: dict, after: dict, path):
    """Open-loop prediction error per window (`sysid.prediction_error`) of the model
    before and after identification: position [mm], velocity [m/s] and tilt [deg] as
    sorted curves (each window's RMS, best to worst), medians in the legend."""
    fig, axes = _subplots(3, figsize=(8, 7), sharex=True)
    panels = (("position_rms", 1e3, "position [mm]"), ("velocity_rms", 1.0,
              "velocity [m/s]"), ("tilt_rms", np.degrees(1.0), "tilt [deg]"))
    for ax, (key, scale, label) in zip(axes, panels, strict=True):
        for name, data, style in (("before", before, "C3"), ("after", after, "C0")):
            values = np.sort(np.asarray(data[key])) * scale
            ax.plot(np.arange(values.size), values, color=style,
                    label=f"{name}: median {np.median(values):.3g}")
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.legend(loc="upper left")
    axes[0].set_title(f"open-loop prediction error over {before['horizon_s']:.2f} s "
                      f"windows ({before['windows']} windows, sorted)")
    axes[-1].set_xlabel("window (sorted by error)")
    return _save(fig, path)


def _cumulative_effort(result):
    return metrics.cumulative_effort(result.thrust, result.thrust_min, result.plant_dt)


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
