"""Recall-vs-threshold PNGs of an :class:`~.scoring.EvalReport` (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _figure():
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=100)
    return plt, fig, ax


def _finish(plt, fig, ax, path: Path, title: str, xlabel: str):
    ax.set_xlabel(xlabel)
    ax.set_ylabel("recall")
    ax.set_ylim(0.0, 1.0)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _curve_with_objects(report, name: str, path: Path, title: str, xlabel: str, scale: float = 1.0):
    m = report.metrics[name]
    plt, fig, ax = _figure()
    x = m.thresholds * scale
    for o, r in zip(m.obj_ids, m.obj_recall):
        ax.plot(x, r, lw=0.8, alpha=0.6, label=f"obj {o}")
    ax.plot(x, m.recall, "k-o", lw=2, ms=3, label=f"all (AR {m.average_recall:.4f})")
    return _finish(plt, fig, ax, path, title + f" - {m.n_targets} targets", xlabel)


def plot_recall_curves(report, out_dir: str | Path, title: str = "") -> list[Path]:
    """Write the PNGs into ``out_dir`` and return their paths.

    * ``recall_mssd.png`` / ``recall_mspd.png``: BOP19 thresholds, overall + per object;
    * ``recall_vsd.png`` (when VSD was computed): recall vs threshold, one line per tau + the mean;
    * ``recall_add.png``: ADD(-S), ADD, ADD-S vs threshold (x diameter), 0.1 d marked;
    * ``recall_proj2d.png``: Proj2D vs threshold (px), 5 px marked.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prefix = (title + ": ") if title else ""
    paths = [
        _curve_with_objects(report, "mssd", out / "recall_mssd.png", prefix + "MSSD", "threshold (x diameter)"),
        _curve_with_objects(report, "mspd", out / "recall_mspd.png", prefix + "MSPD",
                            "threshold (px at image width 640)"),
    ]
    m = report.metrics
    if "vsd" in m:
        v = m["vsd"]
        taus = np.unique(v.taus)
        plt, fig, ax = _figure()
        curves = []
        for tau in taus:
            sel = v.taus == tau
            curves.append(v.recall[sel])
            ax.plot(v.thresholds[sel], v.recall[sel], lw=0.8, alpha=0.6, label=f"tau {tau:.2f}")
        ax.plot(v.thresholds[v.taus == taus[0]], np.mean(curves, axis=0), "k-o", lw=2, ms=3,
                label=f"mean over tau (AR {v.average_recall:.4f})")
        paths.append(_finish(plt, fig, ax, out / "recall_vsd.png",
                             prefix + f"VSD - {v.n_targets} targets with depth", "threshold"))
    if "ad_curve" in m:
        plt, fig, ax = _figure()
        for name, label in (("ad_curve", "ADD(-S)"), ("add_curve", "ADD"), ("adi_curve", "ADD-S")):
            if name in m:
                ax.plot(m[name].thresholds, m[name].recall, lw=1.5, label=label)
        ax.axvline(report.config.ad_th, color="k", lw=0.8, ls="--")
        paths.append(_finish(plt, fig, ax, out / "recall_add.png",
                             prefix + f"ADD family - {m['ad_curve'].n_targets} targets", "threshold (x diameter)"))
    if "proj_curve" in m:
        plt, fig, ax = _figure()
        ax.plot(m["proj_curve"].thresholds, m["proj_curve"].recall, lw=1.5, label="Proj2D")
        ax.axvline(report.config.proj_th, color="k", lw=0.8, ls="--")
        paths.append(_finish(plt, fig, ax, out / "recall_proj2d.png",
                             prefix + f"Proj2D - {m['proj_curve'].n_targets} targets", "threshold (px)"))
    return paths
