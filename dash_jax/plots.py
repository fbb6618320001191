"""Matplotlib figures of simulation results (headless: the Agg backend)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def trajectory_figure(t, x, title, path, extra=None):
    """Position, attitude rates and leg of a state trajectory x: [T, 15]; saved to path.

    extra: optional list of (label, values [T]) drawn in a last panel.
    """
    x = np.asarray(x)
    rows = 3 + (1 if extra else 0)
    fig, ax = plt.subplots(rows, 1, figsize=(8, 2.4 * rows), sharex=True)
    for i, name in enumerate("xyz"):
        ax[0].plot(t, x[:, i], label=name)
    ax[0].set_ylabel("position [m]")
    ax[0].legend(loc="best")
    for i, name in enumerate(("vx", "vy", "vz")):
        ax[1].plot(t, x[:, 8 + i], label=name)
    ax[1].set_ylabel("velocity [m/s]")
    ax[1].legend(loc="best")
    ax[2].plot(t, x[:, 7] * 100)
    ax[2].set_ylabel("leg compression [cm]")
    if extra:
        for label, values in extra:
            ax[3].plot(t[: len(values)], values, label=label)
        ax[3].legend(loc="best")
    ax[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
