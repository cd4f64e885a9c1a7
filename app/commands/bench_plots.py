"""PNG figures like the paper's: image-plane trajectories and error over time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from servo.scenarios.bench import ScenarioResult
from servo.scenarios.metrics import MPE_PX
from servo.scenarios.schema import Scenario


def plot_result(result: ScenarioResult, scenario: Scenario, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    fig, (ax_img, ax_err) = plt.subplots(1, 2, figsize=(11, 4.5))
    for label, tr in result.traces.items():
        f = np.asarray(tr.feature)
        ax_img.plot(f[:, 0], f[:, 1], label=label, lw=1)
        g = np.asarray(tr.goal)
        ax_img.plot(g[:, 0], g[:, 1], "k:", lw=0.8)
        ax_err.plot(tr.t, tr.error_px, label=label, lw=1)
    ax_img.set(
        xlim=(0, 710),
        ylim=(710, 0),
        aspect="equal",
        xlabel="u [px]",
        ylabel="v [px]",
        title=f"{scenario.name}: image-plane trajectories",
    )
    ax_err.axhline(MPE_PX, color="r", ls="--", lw=0.8, label="MPE 30 px")
    ax_err.set(xlabel="t [s]", ylabel="error [px]", title=f"{result.controller} tracking error")
    ax_err.legend(fontsize=7)
    fig.tight_layout()
    out = folder / f"{scenario.name}_{result.controller}_seed{result.seed}.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
