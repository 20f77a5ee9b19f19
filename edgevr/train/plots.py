"""Figures of training runs."""

from __future__ import annotations

from pathlib import Path

from edgevr.train.metrics import read_metrics


def plot_loss_curves(runs: list[dict], path: Path) -> None:
    """Training loss per step of each run ({"lr", "dir"}: a run directory with metrics.jsonl) as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in runs:
        rows = read_metrics(Path(r["dir"]) / "metrics.jsonl")
        ax.plot([x["step"] for x in rows], [x["loss"] for x in rows], label=f"lr {r['lr']:.1e}")
    ax.set_xlabel("step")
    ax.set_ylabel("train loss (answer tokens)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
