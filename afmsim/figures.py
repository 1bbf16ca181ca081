"""Report figures (PNG, matplotlib): Bode plots, loop analysis, tracking runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bode(path: str | Path, model, ref=None, empirical=None) -> Path:
    """Bode plot of an identified model, the published one and an empirical response."""
    plt = _plt()
    f = np.logspace(0, np.log10(0.5 / model.dt * 0.999), 400)
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    for name, mod, style in (("identified (simulated stage)", model, "-"),
                             ("published G(z)", ref, "--")):
        if mod is None:
            continue
        h = mod.frequency_response(f)
        ax1.semilogx(f, 20 * np.log10(np.abs(h)), style, label=name)
        ax2.semilogx(f, np.degrees(np.unwrap(np.angle(h))), style)
    if empirical is not None:
        ax1.semilogx(empirical.f_hz, empirical.magnitude_db, ".", ms=2, alpha=0.4,
                     label="empirical (FFT)")
    ax1.set_ylabel("magnitude (dB)")
    ax2.set_ylabel("phase (deg)")
    ax2.set_xlabel("frequency (Hz)")
    ax1.legend()
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def step_response(path: str | Path, model, ref=None, n: int = 100) -> Path:
    """Unit step responses of the identified stage and the published G(z) (paper Fig. 4),
    over n servo samples; num, den in descending powers of z."""
    from scipy.signal import dlti, dstep

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for name, mod, style in (("identified (simulated stage)", model, "-"),
                             ("published G(z)", ref, "--")):
        if mod is None:
            continue
        t, (y,) = dstep(dlti(mod.num, mod.den, dt=mod.dt), n=n)
        ax.step(t * 1e3, y[:, 0], style, where="post", label=name)
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("z / command")
    ax.set_title("stage step response")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def rc_filters(path: str | Path, q, b, nq: int, nb: int, dt: float) -> Path:
    """The RC's filters (paper Fig. 6): magnitude and phase of q and b, and with their
    advances z^nq q and z^nb b (a linear-phase q advanced by its delay has zero phase);
    phases are drawn where the filter's gain is above -40 dB."""
    plt = _plt()
    f = np.logspace(0, np.log10(0.5 / dt * 0.999), 500)
    z = np.exp(2j * np.pi * f * dt)
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    for name, filt, adv in (("q", q, nq), ("b", b, nb)):
        h = filt.frequency_response(f)
        mag = 20 * np.log10(np.abs(h))
        line, = ax1.semilogx(f, mag, label=name)
        c = line.get_color()
        # the phase only where the filter passes something (a stop band's phase jumps at
        # each zero and means nothing)
        passes = np.where(mag > -40, 1.0, np.nan)
        ax2.semilogx(f, passes * np.degrees(np.unwrap(np.angle(h))), color=c, lw=0.8,
                     label=name)
        ax2.semilogx(f, passes * np.degrees(np.unwrap(np.angle(h * z ** adv))), "--", color=c,
                     label=f"z^{adv} {name}")
    ax1.set_ylabel("magnitude (dB)")
    ax2.set_ylabel("phase (deg)")
    ax2.set_xlabel("frequency (Hz)")
    ax2.set_ylim(-360, 360)
    ax1.legend(fontsize=8)
    ax2.legend(fontsize=8)
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def loop_analysis(path: str | Path, a) -> Path:
    """|L|, |S|, |T| with and without the RC, and the regeneration spectrum R(w)."""
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    db = lambda x: 20 * np.log10(np.abs(x))  # noqa: E731
    for ax, title, pi, rc in ((axes[0, 0], "loop gain L", a.loop_pi, a.loop_rc),
                              (axes[0, 1], "sensitivity S", a.sensitivity_pi, a.sensitivity_rc),
                              (axes[1, 0], "complementary sensitivity T", a.complementary_pi,
                               a.complementary_rc)):
        ax.semilogx(a.f_hz, db(rc), lw=0.6, label="PI + RC")
        ax.semilogx(a.f_hz, db(pi), lw=1.5, label="PI")
        ax.set_title(title)
        ax.set_ylabel("dB")
        ax.legend()
    ax = axes[1, 1]
    ax.semilogx(a.f_hz, a.regeneration)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_title(f"regeneration spectrum R(w), max {a.max_regeneration:.3g}")
    for ax in axes.flat:
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("frequency (Hz)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def tracking(path: str | Path, runs: dict) -> Path:
    """The tracking runs, a row per experiment (PI against PI + RC): the position over
    the reference around the last period's rising edge, the error there, and the RMS
    error of every period (the table's last-period RMS is the last bar pair)."""
    plt = _plt()
    names = list(runs)
    rows = len(names) // 2
    fig, axes = plt.subplots(rows, 3, figsize=(14, 2.7 * rows), squeeze=False)
    for i in range(rows):
        pi, rc = runs[names[2 * i]], runs[names[2 * i + 1]]
        n = pi.period
        k0 = (pi.reference_m.size // n - 1) * n  # the last period's start
        up = k0 + int(np.argmax(np.diff(pi.reference_m[k0:k0 + n]) > 0))
        dt = float(pi.time_s[1] - pi.time_s[0])
        # 4 ms before the edge to 20 ms after: the loops settle within it at 1 and 7 Hz
        w = slice(max(0, up - int(0.004 / dt)), min(pi.reference_m.size, up + int(0.02 / dt)))
        t_ms = (pi.time_s[w] - pi.time_s[up]) * 1e3
        ax = axes[i, 0]
        ax.plot(t_ms, pi.reference_m[w] * 1e9, "k", lw=0.8, label="reference")
        ax.plot(t_ms, pi.position_m[w] * 1e9, lw=0.9, label="PI")
        ax.plot(t_ms, rc.position_m[w] * 1e9, lw=0.9, label="PI + RC")
        ax.set_ylabel("z (nm)")
        ax.set_title(f"{names[2 * i].split(',')[0]}: the last period's rising edge", fontsize=9)
        ax.legend(fontsize=7)
        ax = axes[i, 1]
        ax.plot(t_ms, pi.error_m[w] * 1e9, lw=0.8, label="PI")
        ax.plot(t_ms, rc.error_m[w] * 1e9, lw=0.8, label="PI + RC")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel("error (nm)")
        ax.legend(fontsize=7)
        ax = axes[i, 2]
        k = np.arange(pi.rms_per_period_m.size)
        ax.bar(k - 0.2, pi.rms_per_period_m * 1e9, 0.4, label="PI")
        ax.bar(k + 0.2, rc.rms_per_period_m * 1e9, 0.4, label="PI + RC")
        g = 1 - rc.rms_per_period_m[-1] / pi.rms_per_period_m[-1]
        ax.set_title(f"RMS error per period (last: RC {100 * g:+.1f} % against PI)",
                     fontsize=9)
        ax.set_ylabel("RMS error (nm)")
        ax.set_xticks(k)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("time from the edge (ms)")
    axes[-1, 1].set_xlabel("time from the edge (ms)")
    axes[-1, 2].set_xlabel("period")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def scan_profiles(path: str | Path, profiles: dict[str, dict[str, np.ndarray]],
                  nominal_force_n: float | None = None) -> Path:
    """Per scan speed, as the paper's Figs. 13-14: the last trace's height (PI, PI + RC
    and the true tip-dilated surface, each measured profile offset by its mean distance
    from the true one, the offset profile_error removes), the amplitude error and the
    mean tip force with the nominal force (red); the force axis shows the nominal region
    and the edge spikes beyond it are annotated with their peak."""
    plt = _plt()
    speeds = sorted({k.split("_")[1] for k in profiles}, key=float)
    fig, axes = plt.subplots(3, len(speeds), figsize=(5.5 * len(speeds), 8), squeeze=False)
    for j, sp in enumerate(speeds):
        steady, peaks = [], []
        for ctrl, label in (("pi", "PI"), ("pirc", "PI + RC")):
            p = profiles.get(f"{ctrl}_{sp}")
            if p is None:
                continue
            n = p["x_m"].size // 2
            x = p["x_m"][:n] * 1e6
            h, t = p["height"][:n], p["true"][:n]
            axes[0, j].plot(x, (h + np.mean(t - h)) * 1e9, lw=0.8, label=label)
            axes[1, j].plot(x, p["error"][:n] * 1e9, lw=0.6, label=label)
            f = p["force"][:n] * 1e9
            axes[2, j].plot(x, f, lw=0.6, label=label)
            steady.append(np.percentile(f, 90))
            k = int(np.argmax(f))
            peaks.append(f"{label} {f[k]:.3g} nN at x = {x[k]:.2f} um")  # of the mean
            if ctrl == "pi":
                axes[0, j].plot(x, t * 1e9, "k--", lw=0.8, label="true (dilated)")
        if nominal_force_n is not None:
            axes[2, j].axhline(nominal_force_n * 1e9, color="r", lw=0.8,
                               label=f"nominal {nominal_force_n * 1e9:.3g} nN")
            top = max(3 * nominal_force_n * 1e9, 1.5 * max(steady or [0]))
            axes[2, j].set_ylim(0, top)
            axes[2, j].text(0.02, 0.96, "largest per-period mean: " + "; ".join(peaks),
                            fontsize=7, va="top",
                            transform=axes[2, j].transAxes,
                            bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})
        axes[0, j].set_title(f"grating at {sp} um/s (last trace)")
        axes[0, j].set_ylabel("height (nm)")
        axes[1, j].set_ylabel("amplitude error (nm)")
        axes[2, j].set_ylabel("mean tip force (nN)")
        axes[2, j].set_xlabel("x (um)")
        for ax in axes[:, j]:
            ax.legend(fontsize=7)
            ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def line_profile(sig: dict[str, np.ndarray], line: int, nominal_force_n: float | None = None
                 ) -> bytes:
    """One line against the scan position, as PNG bytes for a recording: the measured
    height (z sensor, trace and retrace, offset by their mean distance to the true
    surface) over the true tip-dilated surface, the amplitude error, and the mean tip
    force with the nominal force."""
    import io

    plt = _plt()
    n = sig["x_m"].size // 2
    x = sig["x_m"][:2 * n] * 1e6
    h, t = -sig["stage_z_m"][:2 * n], sig["true_height_m"][:2 * n]
    h = h + np.mean(t - h)
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(6.4, 4.8))
    axes[0].plot(x[:n], t[:n] * 1e9, "k--", lw=0.8, label="true (dilated)")
    axes[0].plot(x[:n], h[:n] * 1e9, lw=0.9, label="trace")
    axes[0].plot(x[n:], h[n:] * 1e9, lw=0.9, label="retrace")
    axes[1].plot(x[:n], sig["error_m"][:n] * 1e9, lw=0.7, label="trace")
    axes[1].plot(x[n:], sig["error_m"][n:2 * n] * 1e9, lw=0.7, label="retrace")
    f = sig["mean_force_n"][:2 * n] * 1e9
    axes[2].plot(x[:n], f[:n], lw=0.7, label="trace")
    axes[2].plot(x[n:], f[n:], lw=0.7, label="retrace")
    if nominal_force_n is not None:
        axes[2].axhline(nominal_force_n * 1e9, color="r", lw=0.8, label="nominal")
        axes[2].set_ylim(0, max(3 * nominal_force_n * 1e9, 1.5 * np.percentile(f, 90)))
    for ax, label in zip(axes, ("height (nm)", "error (nm)", "mean force (nN)"), strict=True):
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.25)
        ax.legend(fontsize=6, loc="upper right")
    peak = sig["peak_force_n"][:2 * n].max() * 1e9 if "peak_force_n" in sig else np.nan
    axes[0].set_title(f"line {line} against x (largest mean force {f.max():.3g} nN, peak "
                      f"force {peak:.4g} nN)", fontsize=9)
    axes[2].set_xlabel("x (um)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def images(path: str | Path, imgs: dict[str, np.ndarray], size_um: tuple[float, float],
           caption: str = "") -> Path:
    """Height images as the paper shows them: a row per speed, PI | PI + RC in columns,
    +y up, each line's row centred at its y and each pixel at its x over the scanned
    size_um (x, y); heights levelled on their lowest level and relative to it
    (afmsim.imaging), one colour scale per row (shared by the pair) with its bar in nm;
    caption under the figure."""
    from afmsim import imaging

    plt = _plt()
    speeds = sorted({k.split("_")[1] for k in imgs}, key=float)
    fig, axes = plt.subplots(len(speeds), 2, figsize=(9, 4 * len(speeds) + 0.5),
                             squeeze=False)
    for i, sp in enumerate(speeds):
        pair = {c: imgs.get(f"{c}_{sp}") for c in ("pi", "pirc")}
        shown = {c: imaging.shown("height_sensor_m", im) for c, im in pair.items()
                 if im is not None}
        hi = max(v[2] for v in shown.values())
        for j, (c, title) in enumerate((("pi", "PI"), ("pirc", "PI + RC"))):
            ax = axes[i, j]
            if c not in shown:
                ax.set_axis_off()
                continue
            v = shown[c][0]
            lines = v.shape[0]
            pitch = size_um[1] / max(lines - 1, 1)
            ext = [-size_um[0] / 2, size_um[0] / 2, -size_um[1] / 2 - pitch / 2,
                   size_um[1] / 2 + pitch / 2]
            h = ax.imshow(v, origin="lower", cmap="afmhot", vmin=0.0, vmax=hi, extent=ext,
                          aspect="equal", interpolation="nearest")
            ax.set_title(f"{title}, {sp} um/s, {lines} lines ({pitch:.3g} um apart)",
                         fontsize=9)
            ax.set_xlabel("x (um)")
            ax.set_ylabel("y (um)")
        fig.colorbar(h, ax=list(axes[i]), label="height (nm, from the lowest level)",
                     shrink=0.9)
    if caption:
        fig.text(0.02, 0.01, caption, fontsize=8, wrap=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def tune_map(path: str | Path, results: dict, best: tuple[int, int],
             search_path: list[tuple[int, int]] | None = None,
             design: tuple[int, int] | None = None) -> Path:
    """The CSE over (nq, nb) as the paper's Fig. 12: each evaluated pair a cell at its
    integer advances (blank: not evaluated), the search's path (the best pair after
    each sweep, numbered), the optimum and the design's pair marked."""
    from matplotlib.ticker import MaxNLocator

    plt = _plt()
    nqs = sorted({p[0] for p in results})
    nbs = sorted({p[1] for p in results})
    q0, q1, b0, b1 = nqs[0], nqs[-1], nbs[0], nbs[-1]
    grid = np.full((b1 - b0 + 1, q1 - q0 + 1), np.nan)
    for (nq, nb), r in results.items():
        grid[nb - b0, nq - q0] = r.cse
    fig, ax = plt.subplots(figsize=(7, 4.8))
    im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis",
                   extent=[q0 - 0.5, q1 + 0.5, b0 - 0.5, b1 + 0.5], interpolation="nearest")
    fig.colorbar(im, ax=ax, label="CSE (Eq. 11)")
    if search_path:
        xs, ys = [p[0] for p in search_path], [p[1] for p in search_path]
        ax.plot(xs, ys, "-o", color="orangered", mec="white", lw=1.6, ms=6,
                label="search (best after each sweep)")
        for k, (x, y) in enumerate(zip(xs, ys, strict=True)):
            ax.annotate(str(k + 1), (x, y), textcoords="offset points", xytext=(5, 5),
                        color="white", fontsize=8, weight="bold")
    if design is not None:
        ax.plot([design[0]], [design[1]], "s", mfc="none", mec="cyan", ms=12, mew=2,
                label=f"the design's nq = {design[0]}, nb = {design[1]} (the scans')")
    ax.plot([best[0]], [best[1]], "r*", ms=16, mec="white",
            label=f"optimum nq = {best[0]}, nb = {best[1]}")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("nq (samples)")
    ax.set_ylabel("nb (samples)")
    ax.set_title("CSE over the RC advances (blank: not evaluated)")
    ax.legend(fontsize=7, loc="upper right", framealpha=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def nb_phase(path: str | Path, reading, dt: float) -> Path:
    """The phase of b T that nb is read from (paper: the advances read off phase plots),
    with the fitted delay and the phase left after the advance z^nb."""
    plt = _plt()
    f, ph = reading.f_hz, reading.phase_deg
    sel = f <= 3 * reading.band_hz
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(f[sel], ph[sel], lw=1, label=f"b T ({reading.loop})")
    ax.plot(f[sel], -360 * f[sel] * dt * reading.delay_samples, "k--", lw=0.8,
            label=f"fit: {reading.delay_samples:.2f} samples of delay")
    ax.plot(f[sel], ph[sel] + 360 * f[sel] * dt * reading.nb, lw=1,
            label=f"z^nb b T, nb = {reading.nb}")
    ax.axvline(reading.band_hz, color="grey", lw=0.8, ls=":")
    ax.text(reading.band_hz, ax.get_ylim()[1], " fit band (q's cut-off)", fontsize=7,
            va="top")
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("phase (deg)")
    ax.set_title("nb read off the phase of b T")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)
