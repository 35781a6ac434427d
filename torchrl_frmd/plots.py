"""Matplotlib figures of the benchmark report (Agg backend, small PNGs).

* :func:`plot_learning_curves` -- success rate vs training step, mean +- std over training seeds (FRMD Fig. 2);
* :func:`plot_trajectories` -- end-effector paths with the non-smooth points of the robust count marked
  (FRMD Fig. 3; :func:`torchrl_frmd.metrics.nonsmooth_points_robust`);
* :func:`plot_latency` -- p50 per policy call with p90 whiskers, NFE annotated;
* :func:`plot_success_latency` -- success and p50 latency side by side, one bar per policy (the examples).

Every function returns the ``Figure`` (callers inspect or close it) and writes ``out`` when given.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from torchrl_frmd.files import check_writable, figure_metadata, remove_orphans, writer_tag  # noqa: E402
from torchrl_frmd.metrics import nonsmooth_points_robust  # noqa: E402

__all__ = ["plot_learning_curves", "plot_trajectories", "plot_latency", "plot_success_latency", "save_figure",
           "METHOD_COLORS"]

#: fixed colours per method label prefix, so every figure reads the same way
METHOD_COLORS = {"teacher": "tab:blue", "teacher-1": "tab:cyan", "frmd": "tab:red", "dp": "tab:green"}
_DPI = 80


def _color(name: str, i: int) -> str:
    return METHOD_COLORS.get(name, f"C{i % 10}")


def save_figure(fig, out: str | os.PathLike | None):
    """Write ``fig`` as PNG to ``out`` atomically and return it (``out=None``: just return it).

    ``out`` must be new or a figure this project wrote (:func:`torchrl_frmd.files.check_writable`: the PNG's text
    chunks carry the project's marker, which this writes): any other file there is refused with a
    ``FileExistsError`` before anything is written. The write goes through a writer-tagged temporary beside it
    (:mod:`torchrl_frmd.files`, whose orphans of a killed writer go first), then ``os.replace``.
    """
    if out is not None:
        check_writable(out, "figure", hint="give a new file name for the figure")
        directory, name = os.path.split(os.path.abspath(out))
        os.makedirs(directory, exist_ok=True)
        remove_orphans(directory, lambda n: n.startswith(f".{name}.") and n.endswith(".tmp"))
        tmp = os.path.join(directory, f".{name}.{writer_tag()}.tmp")
        try:
            fig.savefig(tmp, dpi=_DPI, bbox_inches="tight", format="png", metadata=figure_metadata())
            os.replace(tmp, out)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
    return fig


def plot_learning_curves(curves: Mapping[str, Sequence[tuple[Sequence[float], Sequence[float]]]], *,
                         title: str = "", out: str | None = None):
    """``curves[method] = [(steps, success_rates) per training seed]`` -> mean +- std band per method.

    Seeds are aligned on the union of their steps (a seed missing a step is left out of that step's mean).

    Examples:
        >>> fig = plot_learning_curves({"frmd": [([0, 10], [0.2, 0.8]), ([0, 10], [0.4, 1.0])]})
        >>> line = fig.axes[0].lines[0]
        >>> list(line.get_xdata()), [round(v, 2) for v in line.get_ydata()]
        ([0.0, 10.0], [0.3, 0.9])
        >>> plt.close(fig)
    """
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for i, (name, runs) in enumerate(curves.items()):
        runs = [(np.asarray(s, float), np.asarray(v, float)) for s, v in runs if len(s)]
        if not runs:
            continue
        steps = np.unique(np.concatenate([s for s, _ in runs]))
        table = np.full((len(runs), len(steps)), np.nan)
        for r, (s, v) in enumerate(runs):
            table[r, np.searchsorted(steps, s)] = v
        mean = np.nanmean(table, 0)
        std = np.nanstd(table, 0)
        c = _color(name, i)
        ax.plot(steps, mean, marker="o", ms=3, color=c, label=f"{name} (n={len(runs)})")
        if len(runs) > 1:
            ax.fill_between(steps, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), color=c, alpha=0.2)
    ax.set_xlabel("training step")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    if ax.lines:
        ax.legend(fontsize=7)
    return save_figure(fig, out)


def plot_trajectories(paths: Mapping[str, torch.Tensor], *, title: str = "", out: str | None = None,
                      spacing: float = 0.005, k_max: float = 1.0):
    """One 3-D panel per method: the end-effector path (metres), robust non-smooth points as red crosses.

    Examples:
        >>> import torch
        >>> corner = torch.tensor([[0., 0, 0], [0.1, 0, 0], [0.1, 0.1, 0]], dtype=torch.float64)
        >>> fig = plot_trajectories({"dp": corner, "frmd": corner[:2]})
        >>> len(fig.axes), fig.axes[0].get_title()
        (2, 'dp: N=1')
        >>> plt.close(fig)
    """
    n = max(1, len(paths))
    fig = plt.figure(figsize=(3.2 * n, 3.2))
    for i, (name, path) in enumerate(paths.items()):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        p = torch.as_tensor(path, dtype=torch.float64)
        bad = nonsmooth_points_robust(p, spacing=spacing, k_max=k_max) if p.shape[0] >= 2 else p[:0]
        ax.plot(p[:, 0].numpy(), p[:, 1].numpy(), p[:, 2].numpy(), color=_color(name, i), lw=1.2)
        ax.scatter(p[:1, 0].numpy(), p[:1, 1].numpy(), p[:1, 2].numpy(), color="k", s=12, marker="o")
        if bad.shape[0]:
            ax.scatter(bad[:, 0].numpy(), bad[:, 1].numpy(), bad[:, 2].numpy(), color="red", s=14, marker="x")
        lo, hi = p.min(0).values.numpy(), p.max(0).values.numpy()
        centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3)
        ax.set_xlim(centre[0] - half, centre[0] + half)  # equal scales: curvature reads correctly
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_title(f"{name}: N={bad.shape[0]}", fontsize=9)
        ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, out)


def plot_latency(stats: Mapping[str, object], *, title: str = "", out: str | None = None, log: bool = True):
    """Bars of p50 ms per policy call with a whisker to p90; each bar labelled with NFE and ms.

    ``stats[name]`` is a :class:`~torchrl_frmd.bench.LatencyStats` or its ``summary()`` dict.

    Examples:
        >>> fig = plot_latency({"frmd": {"p50_ms": 1.5, "p90_ms": 1.7, "nfe": 1},
        ...                     "teacher": {"p50_ms": 14.0, "p90_ms": 15.0, "nfe": 10}})
        >>> [round(b.get_height(), 1) for b in fig.axes[0].patches]
        [1.5, 14.0]
        >>> plt.close(fig)
    """
    names = list(stats)
    get = lambda s, k: s[k] if isinstance(s, Mapping) else getattr(s, k)  # noqa: E731
    p50 = [float(get(stats[n], "p50_ms")) for n in names]
    p90 = [float(get(stats[n], "p90_ms")) for n in names]
    nfe = [get(stats[n], "nfe") for n in names]
    fig, ax = plt.subplots(figsize=(1.3 * len(names) + 2, 3.2))
    x = np.arange(len(names))
    ax.bar(x, p50, color=[_color(n, i) for i, n in enumerate(names)])
    ax.errorbar(x, p50, yerr=[np.zeros(len(names)), np.maximum(np.subtract(p90, p50), 0)], fmt="none", ecolor="k",
                capsize=3, lw=1)
    for xi, v, k in zip(x, p50, nfe):
        ax.annotate(f"{v:.1f} ms\nNFE {k}", (xi, v), ha="center", va="bottom", fontsize=7,
                    xytext=(0, 3), textcoords="offset points")
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylabel("ms per policy call (p50, whisker p90)")
    if log and min(p50) > 0:
        ax.set_yscale("log")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    return save_figure(fig, out)


def plot_success_latency(rows: Mapping[str, Mapping], *, title: str = "", out: str | None = None):
    """Two bar panels: success (%) and p50 latency per chunk (ms), one bar per policy.

    ``rows[name]`` holds ``success_rate`` and ``latency_p50_ms`` (:func:`torchrl_frmd.report.comparison_row`).

    Examples:
        >>> fig = plot_success_latency({"frmd": {"success_rate": 0.9, "latency_p50_ms": 1.5},
        ...                             "teacher": {"success_rate": 1.0, "latency_p50_ms": 14.0}})
        >>> [round(b.get_height(), 1) for b in fig.axes[0].patches], [b.get_height() for b in fig.axes[1].patches]
        ([90.0, 100.0], [1.5, 14.0])
        >>> plt.close(fig)
    """
    names = list(rows)
    colors = [f"C{i % 10}" for i in range(len(names))]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    axes[0].bar(names, [100 * rows[n]["success_rate"] for n in names], color=colors)
    axes[0].set_ylabel("success (%)")
    axes[0].set_ylim(0, 105)
    axes[1].bar(names, [rows[n]["latency_p50_ms"] for n in names], color=colors)
    axes[1].set_ylabel("latency per chunk, p50 (ms)")
    for ax in axes:
        ax.tick_params(axis="x", labelrotation=15, labelsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, out)
