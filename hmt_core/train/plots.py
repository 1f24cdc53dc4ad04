"""The pictures a training run leaves in MLflow: the classifier's confusion matrices (one per driving
direction, as in the paper's confusion-matrix figure) and a servant's predicted against ground-truth
steering over sequential held-out frames (the paper's SRN sample-prediction figures)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def pyplot():
    """matplotlib.pyplot on the Agg backend (imported on first use: matplotlib is slow to import)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, title: str = "") -> Path:
    """Title, tight layout, PNG at 110 dpi, close: the end of every plot of the project."""
    plt = pyplot()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def confusion_matrix(labels: np.ndarray, preds: np.ndarray, n: int) -> np.ndarray:
    """Counts: rows = true class, columns = predicted class."""
    cm = np.zeros((n, n), dtype=np.int64)
    np.add.at(cm, (np.asarray(labels, dtype=np.int64), np.asarray(preds, dtype=np.int64)), 1)
    return cm


def plot_confusion(cms: dict[str, np.ndarray], names: list[str], path: str | Path, title: str = "") -> Path:
    """One panel per entry of `cms` (e.g. 'cw', 'ccw'): row-normalized colours, counts written in."""
    plt = pyplot()
    k = max(1, len(cms))
    fig, axes = plt.subplots(1, k, figsize=(4.6 * k, 4.4), squeeze=False)
    for ax, (label, cm) in zip(axes[0], cms.items()):
        rows = cm.sum(1, keepdims=True)
        frac = np.divide(cm, rows, out=np.zeros_like(cm, dtype=float), where=rows > 0)
        ax.imshow(frac, vmin=0, vmax=1, cmap="Blues")
        acc = np.trace(cm) / max(1, cm.sum())
        ax.set_title(f"{label}: accuracy {100 * acc:.1f}% ({cm.sum()} frames)", fontsize=9)
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
        ax.set_yticks(range(len(names)), names, fontsize=8)
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        for i in range(cm.shape[0]):
            for j in range(cm.shape[1]):
                if cm[i, j]:
                    ax.text(j, i, str(cm[i, j]), ha="center", va="center", fontsize=7,
                            color="white" if frac[i, j] > 0.5 else "black")
    return save_figure(fig, path, title)


def plot_predictions(series: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, title: str = "",
                     max_frames: int = 2000) -> Path:
    """One panel per entry ('cw', 'ccw'): ground truth and prediction over sequential held-out frames."""
    plt = pyplot()
    k = max(1, len(series))
    fig, axes = plt.subplots(k, 1, figsize=(10, 2.8 * k), squeeze=False)
    for ax, (label, (y, yhat)) in zip(axes[:, 0], series.items()):
        y, yhat = np.asarray(y)[:max_frames], np.asarray(yhat)[:max_frames]
        mse = float(np.mean((y - yhat) ** 2)) if len(y) else float("nan")
        ax.plot(y, color="black", lw=1.0, label="ground truth")
        ax.plot(yhat, color="tab:red", lw=1.0, alpha=0.85, label="predicted")
        ax.set_ylim(-105, 105)
        ax.set_ylabel("steering")
        ax.set_title(f"{label}: MSE {mse:.2f} over {len(y)} frames", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("held-out frame (sequential)")
    return save_figure(fig, path, title)
