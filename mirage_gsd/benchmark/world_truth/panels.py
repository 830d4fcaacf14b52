"""The world report's picture: paintings and their real twins, with each answer's disparity and
second-order map, and (with a mirage mask) the mask's gate ``m'`` with its threshold's outline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mirage_gsd import geometry as G

#: answers drawn as disparity, in this order, where the predictions hold them
ANSWER_COLUMNS = {"teacher": "teacher", "student": "student", "gated": "gated", "repair": "repaired"}


def _second_order(disparity: torch.Tensor) -> np.ndarray:
    # the median / mean absolute deviation normalization of the world figures
    z = (disparity - disparity.median()) / (disparity - disparity.median()).abs().mean().clamp_min(1e-6)
    return G.second_order(z)[0, 0].numpy()


def plot_world_examples(data: dict, predictions: dict, out_png: Path, count: int = 4, gates: dict | None = None,
                        threshold: float | None = None) -> Path:
    """Painting and twin rows of ``count`` entries of ``data``: input (ROI outlined), each answer of
    ``predictions`` (name -> image -> disparity (B, 1, H, W)), the teacher's and the student's
    second-order maps; ``gates`` (image -> (m, m') (B, 1, H, W)) adds the gate ``m'`` with the outline
    of ``m >= threshold`` (where the student answers) and a legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    count = min(count, len(data["keys"]))
    answers = [name for name in ANSWER_COLUMNS if name in predictions]
    columns = ["input", *([f"gate m' (m >= {threshold:g})"] if gates else []), *(ANSWER_COLUMNS[a] for a in answers),
               "teacher L", "student L"]
    fig, axes = plt.subplots(2 * count, len(columns), figsize=(2.6 * len(columns), 2.0 * 2 * count), squeeze=False)
    for i in range(count):
        roi = data["roi"][i, 0].numpy()
        for r, image in enumerate(("paint", "twin")):
            row = iter(axes[2 * i + r])
            teacher = predictions["teacher"][image][i : i + 1]
            low, high = float(teacher.quantile(0.01)), float(teacher.quantile(0.99))
            ax = next(row)
            ax.imshow(data[image][i].permute(1, 2, 0).numpy())
            ax.contour(roi, levels=[0.5], colors="yellow", linewidths=0.8)
            ax.set_ylabel(f"{data['keys'][i]} {'painting' if image == 'paint' else 'real twin'}", fontsize=8)
            if gates:
                mask, gate = (g[i, 0].numpy() for g in gates[image])
                ax = next(row)
                ax.imshow(gate, cmap="viridis", vmin=0, vmax=1)
                if mask.max() >= threshold:
                    ax.contour(mask, levels=[threshold], colors="white", linewidths=0.8)
                ax.contour(roi, levels=[0.5], colors="yellow", linewidths=0.6, linestyles="dotted")
            for name in answers:
                next(row).imshow(predictions[name][image][i, 0].numpy(), cmap="Spectral_r", vmin=low, vmax=high)
            response = [_second_order(predictions[who][image][i : i + 1]) for who in ("teacher", "student")]
            vmax = float(np.quantile(response[0], 0.995)) or 1.0
            for value in response:
                next(row).imshow(value, cmap="magma", vmin=0, vmax=vmax)
    for ax, title in zip(axes[0], columns, strict=True):
        ax.set_title(title, fontsize=9)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    if gates:
        fig.legend(handles=[Line2D([], [], color="yellow", lw=1, ls="dotted", label="painted ROI (truth)"),
                            Line2D([], [], color="white", lw=1, label=f"m >= {threshold:g}: the student answers")],
                   loc="lower center", ncol=2, fontsize=8, facecolor="0.3", labelcolor="white")
    fig.tight_layout(rect=(0, 0.02 if gates else 0, 1, 1))
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return Path(out_png)
