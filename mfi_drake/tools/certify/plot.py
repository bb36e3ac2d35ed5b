"""``certificate.png``: V against the bound (29) with the excluded samples shaded by reason,
``|s|_W`` against the layer, the target model's ``K_d`` and the estimator against the truth."""

import math
from pathlib import Path

import numpy as np

from mfi_drake.tools.certify.common import weighted_norm

__all__ = ["plot_certificate", "theorem2_envelope"]

_REASON_COLOURS = {"torque_saturation": "tab:red", "rate_saturation": "tab:orange",
                   "contact_transient": "tab:purple", "boundary_layer": "0.85",
                   "reference_reset": "tab:green"}


def theorem2_envelope(t: np.ndarray, V: np.ndarray, excluded: np.ndarray, a: float,
                      b: float) -> np.ndarray:
    """The bound (29) integrated over each stretch of applicable samples from its first ``V``:
    ``sqrt(V_b(t)) = (sqrt(V_0) + b/a) exp(-a (t - t_0)/2) - b/a`` (``sqrt(V_0) - b (t - t_0)/2``
    when ``a = 0``; clipped at 0); NaN on excluded samples."""
    out = np.full(len(t), np.nan)
    start = None
    for k in range(len(t)):
        if excluded[k] or not np.isfinite(V[k]):
            start = None
            continue
        if start is None:
            start = k
        root0, elapsed = math.sqrt(max(V[start], 0.0)), t[k] - t[start]
        if a > 0.0:
            root = (root0 + b / a) * math.exp(-0.5 * a * elapsed) - b / a
        else:  # lambda_min(K_s) = 0: sqrt(V) falls at b/2 at most
            root = root0 - 0.5 * b * elapsed
        out[k] = max(root, 0.0) ** 2
    return out


def _shade(ax, t, mask, colour, label):
    mask = np.asarray(mask, bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    for i, (k0, k1) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(t[k0], t[min(k1, len(t) - 1)], color=colour, alpha=0.35, lw=0,
                   label=label if i == 0 else None)


def _plot_theorem2(ax, t, data: dict) -> None:
    """V, its bound from each stretch outside the layer, the layer's ultimate bound
    ``V <= 1/2 k_r'' phi^2``, and the excluded samples shaded by the reason counted first."""
    V, constants, layer = data["V"], data["constants"], data.get("layer")
    excluded = np.zeros(len(t), bool)
    for reason, mask in data["reasons"].items():
        _shade(ax, t, mask & ~excluded, _REASON_COLOURS.get(reason, "0.7"), reason)
        excluded |= mask
    if layer is not None:  # tested, by the layer bound: lighter shade
        _shade(ax, t, layer & ~excluded, "0.93", "boundary layer (tested by its bound)")
    ax.semilogy(t, np.maximum(V, 1e-16), color="C0", label="V = 1/2 s^T M_O s")
    bound = theorem2_envelope(t, V, excluded | (layer if layer is not None else False),
                              constants.a, constants.b)
    ax.semilogy(t, np.maximum(bound, 1e-16), color="k", ls="--", lw=0.8,
                label="bound (29) from each stretch outside the layer")
    if data.get("phi") is not None:
        ax.semilogy(t, 0.5 * constants.k_r2 * np.asarray(data["phi"]) ** 2, color="k",
                    ls=":", lw=0.8, label="ultimate bound 1/2 k_r'' phi^2 (layer)")


def _plot_reaching(ax, t, s, results, series) -> None:
    if results["reaching"].get("normalised_by_layer_width"):
        W = np.asarray(results["theorem2"].get("axis_weight", [1.0] * s.shape[1]), float)
        ax.plot(t, weighted_norm(s, W) / series["theorem2"]["phi"],
                label="|s|_W / phi (inside the layer below 1)")
    else:
        ax.plot(t, np.linalg.norm(s, axis=1), label="||s||")
    s_reach = results["reaching"].get("tolerance")
    if s_reach is not None:
        ax.axhline(s_reach, color="k", ls="--", label="s_reach")
    ax.set_title(f"reaching: {results['reaching']['status']}")


def plot_certificate(path: Path, t, log, certificate, series) -> None:
    """Writes the certificate's figure (four panels) to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = certificate["certificates"]
    fig, axes = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    if "theorem2" in series:
        _plot_theorem2(axes[0], t, series["theorem2"])
    axes[0].set_title(f"Theorem 2: {results['theorem2']['status']}")
    _plot_reaching(axes[1], t, np.asarray(log["s"], float), results, series)
    axes[2].plot(t, np.asarray(log["Kd"], float)[:, :3], label=["Kd x", "Kd y", "Kd z"])
    axes[2].set_title(f"Remark 6 passivity: {results['passivity']['status']}, "
                      f"energy balance: {results['energy_balance']['status']}")
    axes[3].plot(t, np.asarray(log["Ke_hat"], float), label=["Ke x", "Ke y", "Ke z"])
    if "Ke_true" in log:
        axes[3].plot(t, np.asarray(log["Ke_true"], float), "k--", lw=0.8)
    axes[3].set_title(f"Theorem 1 (estimator vs truth): {results['theorem1']['status']}")
    axes[3].set_xlabel("t (s)")
    for name, ax in zip(("theorem2", "reaching", "passivity", "theorem1"), axes, strict=True):
        worst = results[name].get("worst_time")
        if worst is not None and results[name]["status"] == "fail":
            ax.axvline(worst, color="r", ls=":", label="worst sample")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
