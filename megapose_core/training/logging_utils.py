"""Training logs of a run folder: ``log.csv`` (one row per logged step), ``log.txt`` (official: one JSON
line per epoch, M ``training/utils.py:write_logs``), ``loss_curves.png``, and TensorBoard when installed.

Only rank 0 writes. Appending is resume-safe: rows of steps beyond the resumed step are dropped first.
"""
from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Dict, List, Mapping, Optional

CSV_NAME = "log.csv"
TXT_NAME = "log.txt"
PNG_NAME = "loss_curves.png"


class RunLogger:
    """CSV / JSON-lines / PNG logger of one run folder.

    Args:
        run_dir: the run folder.
        resume_step: when resuming, rows with ``step > resume_step`` are removed from ``log.csv``.
        tensorboard: write TensorBoard events too if ``torch.utils.tensorboard`` imports.
    """

    def __init__(self, run_dir: str | os.PathLike, resume_step: Optional[int] = None, tensorboard: bool = True):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.run_dir / CSV_NAME
        self.rows: List[Dict[str, float]] = []
        self.fields: List[str] = []
        if self.csv_path.is_file():
            with open(self.csv_path, newline="") as f:
                reader = csv.DictReader(f)
                self.fields = list(reader.fieldnames or [])
                for row in reader:
                    parsed = {k: _num(v) for k, v in row.items() if k is not None}
                    if resume_step is None or parsed.get("step", 0) <= resume_step:
                        self.rows.append(parsed)
            self._rewrite()
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter  # optional dependency
                self.tb = SummaryWriter(str(self.run_dir / "tensorboard"))
            except Exception:
                self.tb = None

    def _rewrite(self) -> None:
        tmp = self.csv_path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            writer.writeheader()
            for row in self.rows:
                writer.writerow({k: row.get(k, "") for k in self.fields})
        os.replace(tmp, self.csv_path)

    def log_step(self, row: Mapping[str, float]) -> None:
        row = {k: float(v) for k, v in row.items()}
        self.rows.append(row)
        new = [k for k in row if k not in self.fields]
        if new:
            self.fields += new
            self._rewrite()
        else:
            with open(self.csv_path, "a", newline="") as f:
                csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(
                    {k: row.get(k, "") for k in self.fields})
        if self.tb is not None:
            step = int(row.get("step", len(self.rows)))
            for k, v in row.items():
                if k != "step" and math.isfinite(v):
                    self.tb.add_scalar(k, v, step)

    def log_epoch(self, record: Mapping[str, float]) -> None:
        """Append one JSON line to ``log.txt`` (official format: a dict per epoch, ``epoch`` included)."""
        clean = {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in record.items()}
        with open(self.run_dir / TXT_NAME, "a") as f:
            f.write(json.dumps(clean) + "\n")

    def plot(self, smooth: int = 20) -> Optional[Path]:
        """Write ``loss_curves.png`` vs. step: the total loss and each iteration's loss, the loss terms of
        iteration 1, the diagnostics (pose errors or classification rates) and the learning rate; raw
        values light, a running mean of ``smooth`` rows dark."""
        if not self.rows:
            return None
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fields = self.fields
        panels = [
            ("loss", [k for k in fields if k == "loss" or k.startswith("loss_TCO-iter=")], True),
            ("loss terms (iteration 1)", [k for k in fields if k in ("loss_orn-iter=1", "loss_xy-iter=1",
                                                                     "loss_z-iter=1")], True),
            ("rotation error (deg)", [k for k in fields if k == "err_rot_deg"], False),
            ("translation error (m)", [k for k in fields if k in ("err_trans_m", "err_z_m")], True),
            ("classification", [k for k in fields if k in ("accuracy", "top1_positive", "recall_positive")], False),
            ("learning rate", [k for k in fields if k == "lr"], False),
        ]
        panels = [p for p in panels if p[1]]
        fig, axes = plt.subplots(len(panels), 1, figsize=(8, 2.6 * len(panels)), sharex=True, squeeze=False)
        for ax, (title, keys, log) in zip(axes[:, 0], panels):
            for i, key in enumerate(keys):
                pts = [(r.get("step", n), r.get(key, float("nan"))) for n, r in enumerate(self.rows)]
                pts = [(x, y) for x, y in pts if math.isfinite(y)]
                if not pts:
                    continue
                xs, ys = zip(*pts)
                color = f"C{i}"
                if key == "lr":
                    ax.plot(xs, ys, color=color, lw=1.4, label=key)
                    continue
                ax.plot(xs, ys, color=color, alpha=0.25, lw=0.8)
                ax.plot(xs, _running_mean(list(ys), smooth), color=color, lw=1.6, label=key)
            if log and all(y > 0 for r in self.rows for k in keys for y in [r.get(k, 1.0)] if math.isfinite(y)):
                ax.set_yscale("log")
            ax.set_title(title, fontsize=9)
            ax.legend(fontsize=7, loc="upper right")
            ax.grid(alpha=0.3)
        axes[-1, 0].set_xlabel("step")
        fig.suptitle(self.run_dir.name, fontsize=10)
        fig.tight_layout()
        path = self.run_dir / PNG_NAME
        tmp = self.run_dir / ".loss_curves.tmp.png"
        fig.savefig(tmp, dpi=90)
        plt.close(fig)
        os.replace(tmp, path)
        return path

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _running_mean(values: List[float], window: int) -> List[float]:
    """Trailing mean over ``window`` values (finite values only are given)."""
    out, acc = [], 0.0
    for i, v in enumerate(values):
        acc += v
        if i >= window:
            acc -= values[i - window]
        out.append(acc / min(i + 1, window))
    return out


def _num(text) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")
