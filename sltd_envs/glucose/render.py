"""``rgb_array`` frames of the day so far (matplotlib, imported only when rendering)."""

from __future__ import annotations

import numpy as np

from sltd_envs.glucose.task import BG_MAX, BG_MIN

PLOT_INSTALL_HINT = 'pip install "sltd[plot]"'


def day_frame(
    minutes: np.ndarray,
    bg: np.ndarray,
    cgm: np.ndarray,
    insulin: np.ndarray,
    cho: np.ndarray,
    weight: np.ndarray,
    title: str,
    size: tuple[int, int] = (640, 480),
) -> np.ndarray:
    """Draw one patient's day and return it as an (H, W, 3) uint8 image.

    Args:
        minutes: Minutes after midnight of each sample, shape (k,).
        bg, cgm: True BG and CGM [mg/dL], shape (k,).
        insulin: Delivered insulin [U/min], shape (k,).
        cho: Carbohydrate eaten [g/min], shape (k,).
        weight: Drift weight of patient a, shape (k,).
        title: Figure title.
        size: (width, height) in pixels.

    Raises:
        ImportError: if matplotlib is not installed.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:  # optional dependency
        raise ImportError(f"render_mode='rgb_array' needs matplotlib: {PLOT_INSTALL_HINT}") from err

    dpi = 80
    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax_bg, ax_dose, ax_w = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2, 1]})
    hours = np.asarray(minutes) / 60.0
    ax_bg.plot(hours, cgm, label="CGM", lw=1)
    ax_bg.plot(hours, bg, label="true BG", lw=1.5)
    ax_bg.axhspan(70, 180, color="green", alpha=0.1)
    ax_bg.axhline(BG_MIN, color="red", lw=0.5)
    ax_bg.axhline(BG_MAX, color="red", lw=0.5)
    ax_bg.set_ylabel("mg/dL")
    ax_bg.legend(loc="upper right", fontsize="small")
    ax_bg.set_title(title, fontsize="small")
    ax_dose.step(hours, insulin, where="post", label="insulin [U/min]")
    ax_dose.set_ylabel("U/min")
    ax_meal = ax_dose.twinx()
    ax_meal.bar(hours, cho, width=1 / 60, color="orange", label="meal [g/min]")
    ax_meal.set_ylabel("g/min")
    ax_w.plot(hours, weight, color="purple")
    ax_w.set_ylim(-0.05, 1.05)
    ax_w.set_ylabel("w (a)")
    ax_w.set_xlabel("hour of day")
    ax_w.set_xlim(0, 24)
    fig.tight_layout()
    canvas.draw()
    frame = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return frame
