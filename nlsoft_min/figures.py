"""The paper's figures, drawn from twin runs (optional: needs the ``plot`` extra, matplotlib).

Paper figures reproduced here:
    tracking_3d      Fig. path_tracking   reference, true and estimated end-effector path
    disturbance      Fig. disturbance     load and EM disturbances, closed vs open loop
    hysteresis_loop  Fig. problem C       the twin's quasi-static hysteresis, y2 against u0
    predictions      (Step 2)             one-step model predictions on held-out data

Every function writes one PNG and returns its Path. The image goes through
``files.atomic_open`` (a temporary file beside the target, then ``os.replace``), so a
failure never leaves a half-written file; like every other writer here, a missing folder
or an OSError is reported as an InputError naming the file.
matplotlib is imported only when a figure is drawn, so numpy stays the one runtime
dependency.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nlsoft_min.data import windows
from nlsoft_min.errors import InputError
from nlsoft_min.files import atomic_open
from nlsoft_min.plant import DT_S, N_AXES, PlantParams, SoftActuator

DPI = 120  # [dots per inch]
SIZE_3D_IN = (6.0, 5.0)  # figure sizes [inch]
SIZE_STACK_IN = (7.0, 7.5)
SIZE_LOOP_IN = (5.5, 4.5)
SIZE_PRED_IN = (7.0, 6.0)


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend; InputError if not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only: no display needed, works on headless machines
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise InputError('matplotlib is not installed: pip install -e ".[plot]" in the '
                         'repository') from e
    return plt


def _save(plt, fig, path_png: str | os.PathLike) -> Path:
    """Write ``fig`` as a PNG to ``path_png`` atomically, close it, return the Path."""
    path = Path(path_png)
    try:
        with atomic_open(path, binary=True) as f:
            # The temporary name does not end in .png, so the format is given explicitly.
            fig.savefig(f, format="png", dpi=DPI)
    finally:
        plt.close(fig)  # pyplot keeps every open figure alive until closed
    return path


def tracking_3d(run: dict, path_png: str | os.PathLike, title: str = "") -> Path:
    """The paper's Fig. path_tracking: reference, true and estimated path in 3-D.

    Args:
        run: a dict from ``experiments.run_path`` with "reference_mm", "position_mm"
            (motion capture) and "y_hat_mm" (the controller's estimate), each (T, 3) [mm].
        path_png: the PNG to write.
        title: figure title (none if empty).
    """
    plt = pyplot()
    fig = plt.figure(figsize=SIZE_3D_IN)
    ax = fig.add_subplot(projection="3d")
    for key, label, style in (("reference_mm", "reference", "k--"),
                              ("position_mm", "true position", "C0-"),
                              ("y_hat_mm", "controller estimate", "C1:")):
        y = np.asarray(run[key], float)  # (T, 3)
        ax.plot(y[:, 0], y[:, 1], y[:, 2], style, lw=1.2, label=label)
    ax.set_xlabel("y0 [mm]")
    ax.set_ylabel("y1 [mm]")
    ax.set_zlabel("y2 [mm]")
    ax.legend(loc="upper left", fontsize="small")
    if title:
        ax.set_title(title)
    return _save(plt, fig, path_png)


def disturbance(result: dict, path_png: str | os.PathLike) -> Path:
    """The paper's Fig. disturbance: (a) y2, (b) u0, (c) the sensors, on one time axis.

    Row k of every run is drawn at t = k dt_s [s].

    Args:
        result: what ``experiments.disturb`` returns: "load_window_s" and "em_window_s"
            (start, stop) [s], and "runs" {"closed", "open", "undisturbed"}, each run with
            "dt_s" [s], "reference_mm" (T, 3), "position_mm" (T, 3) [mm], "u_rad" (T, 2)
            [rad] and "sensors" (T, 11) [normalised].
        path_png: the PNG to write.
    """
    plt = pyplot()
    runs = result["runs"]
    closed, opened, undisturbed = runs["closed"], runs["open"], runs["undisturbed"]
    dt_s = float(closed["dt_s"])

    def time_s(a):
        return np.arange(len(a)) * dt_s  # (T,)

    def panel(ax, lines, ylabel, title):
        """lines: [(values (T,), style, line width, label)]."""
        for values, style, lw, label in lines:
            ax.plot(time_s(values), values, style, lw=lw, label=label)
        ax.set_ylabel(ylabel)
        ax.set_title(title, loc="left", fontsize="medium")

    def column(run, key, j):
        return np.asarray(run[key], float)[:, j]  # (T,)

    fig, (ax_y, ax_u, ax_l) = plt.subplots(3, 1, sharex=True, figsize=SIZE_STACK_IN)
    panel(ax_y, [(column(closed, "reference_mm", 2), "k--", 1.0, "reference"),
                 (column(closed, "position_mm", 2), "C0-", 1.2, "closed loop"),
                 (column(opened, "position_mm", 2), "C3-", 1.0, "open loop")],
          "y2 [mm]", "(a) end-effector height")
    panel(ax_u, [(column(closed, "u_rad", 0), "C0-", 1.2, "closed loop"),
                 (column(undisturbed, "u_rad", 0), "C7--", 1.0, "undisturbed")],
          "u0 [rad]", "(b) servo 0 command")

    sensors = np.asarray(closed["sensors"], float)  # (T, 11)
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 1.0, sensors.shape[1]))
    for j in range(sensors.shape[1]):
        ax_l.plot(time_s(sensors), sensors[:, j], color=colours[j], lw=0.8, label=f"l{j}")
    ax_l.set_ylabel("l [normalised]")
    ax_l.set_xlabel("t [s]")
    ax_l.set_title("(c) sensors, closed loop", loc="left", fontsize="medium")

    for ax in (ax_y, ax_u, ax_l):
        labelled = ax is ax_y  # the windows are named once, in panel (a)'s legend
        ax.axvspan(*result["load_window_s"], color="C1", alpha=0.15, lw=0,
                   label="load" if labelled else None)
        ax.axvspan(*result["em_window_s"], color="C4", alpha=0.15, lw=0,
                   label="EM" if labelled else None)
        ax.grid(alpha=0.3)
    ax_y.legend(fontsize="small", loc="upper left", ncol=3)
    ax_u.legend(fontsize="small", loc="upper left", ncol=2)
    ax_l.legend(fontsize="x-small", loc="upper left", ncol=6)
    fig.tight_layout()
    return _save(plt, fig, path_png)


def hysteresis_loop(path_png: str | os.PathLike, seed: int = 0, period_s: float = 20.0) -> Path:
    """The twin's quasi-static hysteresis (paper Fig. problem C): y2 against u0.

    Servo 0 follows one slow triangle, start -> u_max -> u_min -> start, at a constant
    rate over ``period_s`` [s], one ``plant.step`` per 1/120 s sample; servo 1 holds its
    start angle. Sensor and motion-capture noise are off, so the loop is the mechanics'.

    Args:
        path_png: the PNG to write.
        seed: the plant's seed.
        period_s: duration of the triangle [s]; InputError unless positive and finite.
    """
    if not (np.isfinite(period_s) and period_s > 0.0):
        raise InputError(f"period_s = {period_s}: must be a positive number of seconds")
    plt = pyplot()
    p = PlantParams(sensor_noise=0.0, sensor_drift=0.0, mocap_noise_mm=0.0)
    plant = SoftActuator(p, seed=seed)
    obs = plant.reset()
    start, lo, hi = p.u_start_rad[0], p.u_min_rad[0], p.u_max_rad[0]
    # Corner times in proportion to the angle travelled: a constant rate on every leg.
    legs = np.array([hi - start, hi - lo, start - lo])  # (3,) [rad]
    corners_s = period_s * np.concatenate([[0.0], np.cumsum(legs)]) / legs.sum()  # (4,)
    K = max(3, int(round(period_s / DT_S)))  # samples after the start
    u0_rad = np.interp(np.arange(K + 1) * DT_S, corners_s, [start, hi, lo, start])  # (K+1,)
    y2_mm = np.empty(K + 1)  # (K+1,) y2 read after u0_rad[k] has acted
    y2_mm[0] = obs.position_mm[2]
    u = np.array(p.u_start_rad, float)  # (2,) servo 1 stays here
    for k in range(1, K + 1):
        u[0] = u0_rad[k]
        y2_mm[k] = plant.step(u).position_mm[2]

    fig, ax = plt.subplots(figsize=SIZE_LOOP_IN)
    # The three legs (rising, falling, rising) in two colours, so both branches show.
    k_corner = np.minimum(np.round(corners_s / DT_S).astype(int), K)  # (4,) sample indices
    for leg, colour, label in ((0, "C0", "u0 rising"), (1, "C3", "u0 falling"), (2, "C0", None)):
        k = slice(k_corner[leg], k_corner[leg + 1] + 1)
        ax.plot(u0_rad[k], y2_mm[k], color=colour, lw=1.2, label=label)
    ax.plot(u0_rad[0], y2_mm[0], "ko", ms=5, label="start")
    ax.set_xlabel("u0 [rad]")
    ax.set_ylabel("y2 [mm]")
    ax.set_title(f"twin, servo 0 triangle over {period_s:g} s (servo 1 held)", fontsize="medium")
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(plt, fig, path_png)


def predictions(model, dataset, path_png: str | os.PathLike, seconds: float = 10.0) -> Path:
    """One-step predictions y_hat_{t+1} = h(x_t) against measured y_{t+1} (Step 2).

    Draws the first ``seconds`` of the first episode of ``dataset``, one panel per axis,
    against the target's time t_{t+1} measured from the episode's first sample [s].

    Args:
        model: a RecursiveModel (``predict``, ``n_d``, ``d_d``).
        dataset: a data.Dataset, e.g. from ``data.load`` or ``data.collect``.
        path_png: the PNG to write.
        seconds: how much of the episode to draw [s]; InputError unless positive.
    """
    if not (np.isfinite(seconds) and seconds > 0.0):
        raise InputError(f"seconds = {seconds}: must be a positive number of seconds")
    plt = pyplot()
    X, Y, t = windows(dataset, model.n_d, model.d_d)  # (M, p), (M, n), (M,)
    if t.size == 0:
        raise InputError(f"dataset of {len(dataset)} rows: too short for a model with "
                         f"n_d = {model.n_d}, d_d = {model.d_d}")
    first, stop = dataset.episodes()[0]
    t_target_s = dataset.t_s[t + 1] - dataset.t_s[first]  # (M,) time of y_{t+1} [s]
    keep = (t < stop) & (t_target_s <= seconds + 0.5 * DT_S)  # half a sample: float rounding
    Y_hat = model.predict(X[keep])  # (M', n) [mm]
    Y, t_plot = Y[keep], t_target_s[keep]
    rmse_mm = np.sqrt(np.mean((Y_hat - Y) ** 2, axis=0))  # (n,)

    fig, axes = plt.subplots(N_AXES, 1, sharex=True, figsize=SIZE_PRED_IN)
    for j, ax in enumerate(axes):
        ax.plot(t_plot, Y[:, j], "k-", lw=1.2, label="measured")
        ax.plot(t_plot, Y_hat[:, j], "C1--", lw=1.0, label=f"one step, RMSE {rmse_mm[j]:.3f} mm")
        ax.set_ylabel(f"y{j} [mm]")
        ax.legend(fontsize="small", loc="upper right")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(f"{model.architecture}: one-step predictions, first episode",
                      fontsize="medium")
    fig.tight_layout()
    return _save(plt, fig, path_png)
