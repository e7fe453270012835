"""Figures (matplotlib, PNG). Inputs are plain numpy arrays of one case; no simulation here."""

from __future__ import annotations

import sys

import matplotlib

if "ipykernel" not in sys.modules:
    matplotlib.use("Agg")  # figures go to files: no display needed (a notebook's kernel keeps its own backend)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..analysis.statistics import wilson_interval  # noqa: E402

AXIS_LABELS = ("x (m)", "y (m)", "z (m)", "φ (rad)", "θ (rad)", "ψ (rad)")


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _valid(alive):
    return np.asarray(alive, dtype=bool)


def tracking_errors(path, t, e, rho, lo, hi, alive, title):
    """Six tracking errors inside their envelope (the paper's Figs 4, 6, 8, 10, 12, 14)."""
    ok = _valid(alive)
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    for i, ax in enumerate(axes.flat):
        ax.plot(t[ok], e[ok, i], "C0", lw=1.2, label="e")
        ax.plot(t, hi[i] * rho[:, i], "k--", lw=0.8, label="bounds of (4)")
        ax.plot(t, lo[i] * rho[:, i], "k--", lw=0.8)
        ax.set_title(f"e_{AXIS_LABELS[i].split()[0]}")
        ax.set_ylabel(AXIS_LABELS[i])
        ax.grid(alpha=0.3)
        if not ok.all():
            ax.axvline(t[ok][-1], color="r", lw=0.8, label="rollout ends")
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title)
    _save(fig, path)


def observation_errors(path, t, D, D_hat, alive, title):
    """Observation errors D − D̂ of the six axes (Figs 5, 7, 9, 11, 13, 15)."""
    ok = _valid(alive)
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    units = ("m/s²",) * 3 + ("rad/s²",) * 3
    for i, ax in enumerate(axes.flat):
        ax.plot(t[ok], (D - D_hat)[ok, i], "C3", lw=1.0)
        ax.set_title(f"D − D̂, axis {AXIS_LABELS[i].split()[0]}")
        ax.set_ylabel(units[i])
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(title)
    _save(fig, path)


def comparison(path, t, series, axis, title):
    """One axis's error for several controllers with their envelopes (Figs 16, 17).

    series: {label: (e_axis, upper_bound, lower_bound, alive)}."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for j, (label, (e, upper, lower, alive)) in enumerate(series.items()):
        ok = _valid(alive)
        ax.plot(t[ok], e[ok], f"C{j}", lw=1.3, label=label)
        ax.plot(t, upper, f"C{j}--", lw=0.7)
        ax.plot(t, lower, f"C{j}--", lw=0.7)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"e, {AXIS_LABELS[axis]}")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title)
    _save(fig, path)


def thrusters(path, t, u, u_c, u_max, alive, title):
    """Commanded u and applied u_c of the eight thrusters with the limit."""
    ok = _valid(alive)
    fig, axes = plt.subplots(2, 4, figsize=(14, 5.5), sharex=True, sharey=True)
    for i, ax in enumerate(axes.flat):
        ax.plot(t[ok], u[ok, i], "C1", lw=0.8, label="u (commanded)")
        ax.plot(t[ok], u_c[ok, i], "C0", lw=1.0, label="u_c (applied)")
        ax.axhline(u_max, color="k", ls=":", lw=0.8)
        ax.axhline(-u_max, color="k", ls=":", lw=0.8, label="±u_max")
        ax.set_title(f"thruster {i + 1}")
        ax.grid(alpha=0.3)
        ax.set_ylim(-2.0 * u_max, 2.0 * u_max)
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    for ax in axes[:, 0]:
        ax.set_ylabel("thrust (N)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title)
    _save(fig, path)


def fault_profiles(path, t, profiles):
    """k(t) of thruster 1 for each fault profile. profiles: {label: k (T,)}."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for label, k in profiles.items():
        ax.plot(t, k, lw=1.3, label=label)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("loss of effectiveness k₁₁")
    ax.set_ylim(-0.05, 1.0)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("Thruster fault profiles (35)–(37), clipped to [0, 1]")
    _save(fig, path)


def path3d(path, eta, eta_d, alive, title):
    ok = _valid(alive)
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(eta_d[:, 0], eta_d[:, 1], eta_d[:, 2], "k--", lw=1.0, label="desired η_d")
    ax.plot(eta[ok, 0], eta[ok, 1], eta[ok, 2], "C0", lw=1.3, label="vehicle η")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m, down)")
    ax.invert_zaxis()
    ax.legend()
    ax.set_title(title)
    _save(fig, path)


def current_sweep(path, amplitudes, curves, limits, title):
    """max |e|/ρ against the current amplitude, with the thrust budget's limits.

    curves: {label: (max_ratio (n,), violated (n,))}; limits: {label: amplitude}."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for j, (label, (ratio, violated)) in enumerate(curves.items()):
        ax.plot(amplitudes, ratio, f"C{j}o-", ms=4, label=label)
        v = np.asarray(violated, dtype=bool)
        ax.plot(amplitudes[v], ratio[v], f"C{j}x", ms=9, mew=2)
    for j, (label, a) in enumerate(limits.items()):
        ax.axvline(a, color=f"C{j + 3}", ls="--", lw=1.0, label=label)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xlabel("current amplitude A (m/s); peak speed 2A")
    ax.set_ylabel("max |e|/ρ over the valid run (× = envelope left)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    _save(fig, path)


def umax_sweep(path, u_max, curves, title):
    """Tracking cost, saturation and envelope ratio against u_max for several controllers.

    curves: {label: dict(int_e2=…, saturation=…, max_ratio=…)} arrays over u_max."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    names = (("int_e2", "∫‖e‖² dt (m², rad²·s)"), ("saturation", "share of steps saturated"),
             ("max_ratio", "max |e|/ρ"))
    for ax, (key, label) in zip(axes, names):
        for j, (name, c) in enumerate(curves.items()):
            ax.plot(u_max, c[key], f"C{j}o-", ms=4, label=name)
            ended = np.asarray(c["violated"], dtype=bool)
            ax.plot(u_max[ended], c[key][ended], f"C{j}x", ms=9, mew=2)
        ax.set_xlabel("u_max (N)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title + "  (× = envelope left; metrics of the valid part)")
    _save(fig, path)


def literal_current(path, t, e, rho, lo, hi, alive, current_speed, sustainable, title):
    """The literal current: errors until the envelope is lost, and the current speed."""
    ok = _valid(alive)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for i in range(6):
        a1.plot(t[ok], e[ok, i] / (np.where(e[0, i] >= 0, hi[i], -lo[i]) * rho[ok, i]), lw=1.0,
                label=AXIS_LABELS[i].split()[0])
    a1.axhline(1, color="k", lw=0.8)
    a1.axhline(0, color="k", lw=0.8)
    a1.set_ylabel("e_i / (bound on e(0)'s side)")
    a1.legend(ncol=6, fontsize=8)
    a1.grid(alpha=0.3)
    a2.plot(t, current_speed, "C0", label="current speed V_c (m/s)")
    a2.axhline(sustainable, color="C3", ls="--", label=f"sustainable speed {sustainable:.2f} m/s")
    if not ok.all():
        for a in (a1, a2):
            a.axvline(t[ok][-1], color="r", lw=0.8)
    a2.set_xlabel("t (s)")
    a2.set_ylabel("m/s")
    a2.grid(alpha=0.3)
    a2.legend()
    fig.suptitle(title)
    _save(fig, path)


def mc_histograms(path, data_by_run, labels, title):
    """Histograms of per-scenario quantities, one colour per run.

    data_by_run: {run: {quantity: (n,) array}}; labels: {quantity: axis label}."""
    fig, axes = plt.subplots(1, len(labels), figsize=(4 * len(labels), 3.8), squeeze=False)
    for ax, (key, label) in zip(axes[0], labels.items()):
        data = {c: np.asarray(d[key], dtype=float) for c, d in data_by_run.items()}
        finite = np.concatenate([d[np.isfinite(d)] for d in data.values()])
        if finite.size == 0:
            continue
        bins = np.linspace(finite.min(), finite.max() + 1e-12, 40)
        for j, (c, d) in enumerate(data.items()):
            ax.hist(d[np.isfinite(d)], bins=bins, alpha=0.55, color=f"C{j}", label=c)
        ax.set_xlabel(label)
        ax.set_ylabel("scenarios")
        ax.grid(alpha=0.3)
    axes[0, 0].legend()
    fig.suptitle(title)
    _save(fig, path)


def mc_success_map(path, x, y, ok_by_controller, xlabel, ylabel, title, bins=8):
    """Success rate binned over two sampled parameters, one panel per controller."""
    n = len(ok_by_controller)
    fig, axes = plt.subplots(1, n, figsize=(6 * n, 4.6), squeeze=False)
    xe = np.linspace(np.nanmin(x), np.nanmax(x) + 1e-12, bins + 1)
    ye = np.linspace(np.nanmin(y), np.nanmax(y) + 1e-12, bins + 1)
    for ax, (c, ok) in zip(axes[0], ok_by_controller.items()):
        tot, _, _ = np.histogram2d(x, y, bins=(xe, ye))
        good, _, _ = np.histogram2d(x[ok], y[ok], bins=(xe, ye))
        with np.errstate(invalid="ignore"):
            rate = good / tot
        im = ax.pcolormesh(xe, ye, rate.T, vmin=0, vmax=1, cmap="RdYlGn")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(c)
        fig.colorbar(im, ax=ax, label="success rate")
    fig.suptitle(title)
    _save(fig, path)


def mc_success_curve(path, x, ok_by_controller, xlabel, title, limits=None, bins=10):
    """Success rate (with 95 % Wilson bars) against one sampled parameter."""
    edges = np.linspace(np.nanmin(x), np.nanmax(x) + 1e-12, bins + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for j, (c, ok) in enumerate(ok_by_controller.items()):
        idx = np.digitize(x, edges) - 1
        rate, lo, hi = [], [], []
        for b in range(bins):
            sel = idx == b
            k, m = int(ok[sel].sum()), int(sel.sum())
            rate.append(k / m if m else np.nan)
            w = wilson_interval(k, m) if m else (np.nan, np.nan)
            lo.append(w[0])
            hi.append(w[1])
        rate, lo, hi = map(np.asarray, (rate, lo, hi))
        ax.errorbar(centres, rate, yerr=np.maximum(0.0, [rate - lo, hi - rate]), fmt=f"C{j}o-", capsize=3, label=c)
    for j, (label, value) in enumerate((limits or {}).items()):
        ax.axvline(value, color=f"C{j + 3}", ls="--", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (envelope kept all run)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    _save(fig, path)


def frontier(path, records, title):
    """The fault-tolerance frontier: per fault type and flight, the largest budget margin of a verified
    counterexample (a dot) and the lowest probed margin above it where none was found (the bar's top)."""
    types = list(dict.fromkeys(r["fault_type"] for r in records))
    labels = list(dict.fromkeys(r["label"] for r in records))
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.8 / max(len(labels), 1)
    for j, label in enumerate(labels):
        for i, ft in enumerate(types):
            r = next((r for r in records if r["label"] == label and r["fault_type"] == ft), None)
            if r is None:
                continue
            x = i + (j - (len(labels) - 1) / 2) * width
            top = r["none_found_above"]
            name = label if i == 0 else None
            if r["found"] is None:  # none found at the lowest margin probed
                ax.plot([x], [top], "v", color=f"C{j}", ms=7, label=name)
            else:
                ax.plot([x], [r["found"]], "o", color=f"C{j}", label=name)
                if top is not None:
                    ax.plot([x, x], [r["found"], top], color=f"C{j}", lw=2, alpha=0.5)
    ax.axhline(0.0, color="k", lw=0.8, ls="--")
    ax.set_xticks(range(len(types)), types)
    ax.set_ylabel("budget margin (docs/model.md §10)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    _save(fig, path)


def search_progress(path, runs, title):
    """The smallest robustness a method has reached against the forward-equivalents it has spent (one
    line per seed), with the cost of every counterexample marked."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for j, (method, records) in enumerate(runs.items()):
        for k, r in enumerate(records):
            if r.get("history"):
                cost = [h["cost"] for h in r["history"]]
                ax.plot(cost, [max(h["min_robustness"], 1e-6) for h in r["history"]], color=f"C{j}", alpha=0.6,
                        label=method if k == 0 else None)
            for c in r["counterexamples"]:
                ax.axvline(c["cost"], color=f"C{j}", lw=0.6, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("forward-rollout equivalents")
    ax.set_ylabel("smallest robustness R in the batch")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    _save(fig, path)
