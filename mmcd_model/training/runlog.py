"""Per-epoch training log: `log.csv` and PNG plots of loss, ADR and IR (rank 0 writes them)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from mmcd_data.io.atomic import atomic_path, write_text
from mmcd_data.report.missing import format_figure

COLUMNS = (
    "epoch",
    "step",
    "lr",
    "loss",
    "adr",
    "ir",
    "val_loss",
    "val_adr",
    "val_ir",
    "val_score",
    "samples",
    "seconds",
    "samples_per_s",
)  # the val_* columns stay empty without validation trials
PLOTS = (("loss", "training loss"), ("adr", "ADR (train)"), ("ir", "IR (train)"))


def write_csv(path: Path, history: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in history:
        w.writerow({k: _fmt(row.get(k)) for k in COLUMNS})
    write_text(path, buf.getvalue())


def _fmt(v):
    if isinstance(v, float):
        return format_figure(v, ".6g", missing="")
    return v


def write_plots(folder: Path, history: list[dict]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    epochs = [r["epoch"] for r in history]
    written = []
    for key, title in PLOTS:
        fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
        ax.plot(epochs, [r[key] for r in history], marker="o")
        ax.set_xlabel("epoch")
        ax.set_ylabel(key)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = Path(folder) / f"{key}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
        plt.close(fig)
        written.append(path)
    return written
