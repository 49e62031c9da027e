"""The paper's Figures 4-9 and Table 1 from relsvc logs, as PNG files (matplotlib: the
optional extra `plots`, imported only when a figure is drawn).

One log or several (e.g. the proposed and the compared controller on the same mission): the
figures overlay them, as the paper's do.
- fig4_paths_W.png   3D paths in {W}: the object, the reference (placed in W by the object's
                     pose) and the vehicle (Figure 4). NED: the z axis points down.
- fig5_paths_C.png   3D paths in {C}: reference and vehicle relative to the object (Figure 5).
- fig6_time_W.png    time responses in {W}: x, y, z and roll, pitch, yaw of vehicle and
                     reference (Figure 6).
- fig7_time_C.png    time responses in {C}: P vs P_d and the relative attitude vs R_d (Figure 7).
- fig8_wrench.png    the control wrench requested (and, thin, applied) in {B} (Figure 8).
- fig9_radar.png     two or more logs: the six metrics, each normalised by its maximum over
                     the logs (Figure 9).
- table1.png         two or more logs: Table 1 (RMSE per axis) and the six metrics side by side.
Positions come from the truth when the log has it (dry runs, offline runs), else from the
controller's estimate; the figures say which.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from relsvc import analysis as A

COLORS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")
METRICS6 = (("mae_pos_m", "MAE$_{pos}$ [m]"), ("mae_ori_deg", "MAE$_{ori}$ [deg]"),
            ("mai_pos_N", "MAI$_{pos}$ [N]"), ("mai_ori_Nm", "MAI$_{ori}$ [N m]"),
            ("mti_pos_N_per_s", "MTI$_{pos}$ [N/s]"), ("mti_ori_Nm_per_s", "MTI$_{ori}$ [N m/s]"))
RMSE_AXES = (("x_mm", "x [mm]"), ("y_mm", "y [mm]"), ("z_mm", "z [mm]"), ("roll_deg", "roll [deg]"),
             ("pitch_deg", "pitch [deg]"), ("yaw_deg", "yaw [deg]"))


class PlotsUnavailable(RuntimeError):
    pass


def _plt():
    try:
        import matplotlib
    except ImportError:
        raise PlotsUnavailable("plots need matplotlib, which is not installed: "
                               "pip install 'relsvc[plots]' (or pip install matplotlib)") from None
    matplotlib.use("Agg")           # files only, never a window
    import matplotlib.pyplot as plt
    return plt


def series(d: A.LogData) -> dict:
    """Everything the figures draw, per engaged tick, from one log."""
    eng = A.engaged_ticks(d.ticks)
    if not eng:
        raise ValueError(f"{d.path}: no engaged tick to plot")
    tr = A.truth_arrays(d.truth)
    c = A.tracking_columns(eng, None if tr is None else A.TruthTable(tr))
    if tr is None:
        # no truth: the controller's own estimate of vehicle and object in W
        n = len(eng)
        est = [r.get("estimate") or {} for r in eng]
        c["p_WB"] = A.column(est, lambda e: e.get("p_WB"), 3)
        c["p_WC"] = A.column(est, lambda e: e.get("p_WC"), 3)
        q = A.column(est, lambda e: e.get("q_WC"), 4)
        qb = A.column(est, lambda e: e.get("q_WB"), 4)
        c["R_WC"] = A.quats_to_R(np.where(np.isfinite(q), q, [1.0, 0, 0, 0]))
        c["R_WB"] = A.quats_to_R(np.where(np.isfinite(qb), qb, [1.0, 0, 0, 0]))
        assert c["p_WB"].shape == (n, 3)
    s = {"t": c["t"] - c["t"][0], "P": c["P"], "P_d": c["P_d"], "p_WB": c["p_WB"], "p_WC": c["p_WC"],
         "tau_req": c["tau_req"], "tau_applied": c["tau_applied"], "source": "truth" if tr is not None else "estimate"}
    s["ref_W"] = c["p_WC"] + np.einsum("nij,nj->ni", c["R_WC"], c["P_d"])
    s["eul_C"] = np.degrees(A.euler_of(c["R_CB"]))
    s["eul_d_C"] = np.degrees(A.euler_of(c["R_d"]))
    s["eul_W"] = np.degrees(A.euler_of(c["R_WB"]))
    s["eul_d_W"] = np.degrees(A.euler_of(np.einsum("nij,njk->nik", c["R_WC"], c["R_d"])))
    return s


def log_labels(datas) -> list[str]:
    """A legend label per log: its controller variant, or its file name where two share one."""
    ctl = [d.controller for d in datas]
    if len(set(ctl)) == len(ctl):
        return ctl
    return [d.label or d.path.stem for d in datas]


def _ned3d(ax, xl="x (north) [m]", yl="y (east) [m]", zl="z (down) [m]"):
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    ax.set_zlabel(zl)
    ax.invert_zaxis()               # NED: depth grows downwards on the page


def _equal3d(ax, pts):
    pts = np.concatenate([p[np.all(np.isfinite(p), axis=1)] for p in pts])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 0.5)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] + half, mid[2] - half)   # inverted: down is down


def _shadows(ax, paths, colors):
    """Each path's projection on the floor of the box (the deepest z, NED), thin and light: a
    3D line alone does not show how deep it is."""
    floor = max(ax.get_zlim())
    for i, (p, c) in enumerate(zip(paths, colors)):
        ax.plot(p[:, 0], p[:, 1], np.full(len(p), floor), color=c, lw=0.6, alpha=0.35,
                label="shadows on the floor" if i == 0 else None)


def fig_paths_W(plt, S, labels, path):
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    s0 = S[0]
    ax.plot(*s0["p_WC"].T, color="k", lw=2.0, label="object (origin of {C})")
    for s, lab, col in zip(S, labels, COLORS):
        ax.plot(*s["ref_W"].T, color=col, lw=1.0, ls="--", label=f"reference ({lab})")
        ax.plot(*s["p_WB"].T, color=col, lw=1.4, label=f"vehicle ({lab})")
    ax.scatter(*s0["p_WC"][0], color="k", marker="o", s=25)
    ax.scatter(*s0["p_WB"][0], color=COLORS[0], marker="^", s=25, label="vehicle start")
    _ned3d(ax)
    _equal3d(ax, [s["p_WB"] for s in S] + [s0["p_WC"]] + [s["ref_W"] for s in S])
    _shadows(ax, [s0["p_WC"]] + [s["p_WB"] for s in S], ["k"] + list(COLORS[:len(S)]))
    ax.set_title(f"3D paths in {{W}} (Fig. 4), {s0['t'][-1]:.0f} s, positions from the {s0['source']}")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_paths_C(plt, S, labels, path):
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*S[0]["P_d"].T, color="k", lw=1.2, ls="--", label="reference $P_d$")
    for s, lab, col in zip(S, labels, COLORS):
        ax.plot(*s["P"].T, color=col, lw=1.2, label=f"vehicle $P$ ({lab})")
    ax.scatter(0, 0, 0, color="k", marker="o", s=30, label="object (origin of {C})")
    _ned3d(ax, "x$_C$ [m]", "y$_C$ [m]", "z$_C$ [m] (down)")
    _equal3d(ax, [s["P"] for s in S] + [S[0]["P_d"], np.zeros((1, 3))])
    _shadows(ax, [S[0]["P_d"]] + [s["P"] for s in S], ["k"] + list(COLORS[:len(S)]))
    ax.set_title("3D paths in {C}, relative to the object (Fig. 5)")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _time6(plt, S, labels, path, key, ref_key, eul_key, eul_ref_key, title, pos_names, ang_names):
    fig, axs = plt.subplots(3, 2, figsize=(11, 7.5), sharex=True)
    for i in range(3):
        for col_i, (k, rk, name, unit) in enumerate(((key, ref_key, pos_names[i], "m"),
                                                      (eul_key, eul_ref_key, ang_names[i], "deg"))):
            ax = axs[i, col_i]
            ax.plot(S[0]["t"], S[0][rk][:, i], color="k", lw=1.0, ls="--", label="reference")
            for s, lab, c in zip(S, labels, COLORS):
                ax.plot(s["t"], s[k][:, i], color=c, lw=1.0, label=lab)
            ax.set_ylabel(f"{name} [{unit}]")
            ax.grid(alpha=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("time since engage [s]")
    axs[0, 0].legend(fontsize=8, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def fig_time_W(plt, S, labels, path):
    _time6(plt, S, labels, path, "p_WB", "ref_W", "eul_W", "eul_d_W",
           "Time response in {W} (Fig. 6): vehicle position and attitude (ZYX Euler)",
           ("x (north)", "y (east)", "z (down)"), ("roll", "pitch", "yaw"))


def fig_time_C(plt, S, labels, path):
    _time6(plt, S, labels, path, "P", "P_d", "eul_C", "eul_d_C",
           "Time response in {C} (Fig. 7): position P of the vehicle and attitude R$_{CB}$ relative to the object",
           ("x$_C$", "y$_C$", "z$_C$"), ("roll rel. C", "pitch rel. C", "yaw rel. C"))


def fig_wrench(plt, S, labels, path):
    names = ("X [N]", "Y [N]", "Z [N]", "K [N m]", "M [N m]", "N [N m]")
    fig, axs = plt.subplots(3, 2, figsize=(11, 7.5), sharex=True)
    for j in range(6):
        ax = axs[j % 3, j // 3]
        for s, lab, c in zip(S, labels, COLORS):
            ax.plot(s["t"], s["tau_req"][:, j], color=c, lw=0.9, label=f"requested ({lab})")
            if np.isfinite(s["tau_applied"][:, j]).any():
                ax.plot(s["t"], s["tau_applied"][:, j], color=c, lw=0.6, alpha=0.45, label=f"applied ({lab})")
        ax.set_ylabel(names[j])
        ax.grid(alpha=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("time since engage [s]")
    axs[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle("Control wrench in {B} (Fig. 8): forces X, Y, Z and moments K, M, N")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def fig_radar(plt, M, labels, path):
    vals = np.array([[m[k] for k, _ in METRICS6] for m in M], float)
    top = vals.max(axis=0)
    norm = vals / np.where(top > 0, top, 1.0)
    ang = np.linspace(0, 2 * np.pi, len(METRICS6), endpoint=False)
    fig = plt.figure(figsize=(6.5, 6.0))
    ax = fig.add_subplot(projection="polar")
    for row, lab, c in zip(norm, labels, COLORS):
        ax.plot(np.append(ang, ang[0]), np.append(row, row[0]), color=c, lw=1.6, label=lab)
        ax.fill(np.append(ang, ang[0]), np.append(row, row[0]), color=c, alpha=0.15)
    ax.set_xticks(ang)
    ax.set_xticklabels([n.split(" [")[0] for _, n in METRICS6])
    ax.set_ylim(0, 1.05)
    ax.set_yticks([0.25, 0.5, 0.75, 1.0])
    ax.set_rlabel_position(30)      # between two spokes, clear of the axis labels
    ax.set_title("Normalised metrics (Fig. 9): each divided by its maximum over the logs", pad=18)
    ax.legend(loc="lower right", bbox_to_anchor=(1.12, -0.08), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_table1(plt, M, labels, path):
    rows = [n for _, n in RMSE_AXES] + [n for _, n in METRICS6]
    cells = []
    for (k, _) in RMSE_AXES:
        cells.append([f"{m['rmse'][k]:.3g}" for m in M])
    for (k, _) in METRICS6:
        cells.append([f"{m[k]:.3g}" for m in M])
    fig, ax = plt.subplots(figsize=(2.2 + 1.8 * len(M), 4.0))
    ax.axis("off")
    tab = ax.table(cellText=cells, rowLabels=[("RMSE " + r) if i < 6 else r for i, r in enumerate(rows)],
                   colLabels=labels, loc="center", cellLoc="right")
    tab.scale(1.0, 1.35)
    tab.auto_set_font_size(False)
    tab.set_fontsize(9)
    ax.set_title("Table 1 (RMSE in {C}) and the six metrics", pad=4)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def table1_text(M, labels) -> str:
    """Table 1 and the six metrics side by side, as text."""
    w = max(12, *(len(x) + 2 for x in labels))
    lines = [f"{'':<22}" + "".join(f"{lab:>{w}}" for lab in labels)]
    for k, n in RMSE_AXES:
        lines.append(f"{'RMSE ' + n:<22}" + "".join(f"{m['rmse'][k]:>{w}.4g}" for m in M))
    for k, n in METRICS6:
        lines.append(f"{n.replace('$', '').replace('_{', '_').replace('}', ''):<22}" + "".join(f"{m[k]:>{w}.4g}" for m in M))
    return "\n".join(lines)


def plot_logs(datas: list, metrics: list, outdir: str | Path) -> list[Path]:
    """Write the figures for these logs (overlaid) into outdir; returns the files written."""
    plt = _plt()
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    labels = log_labels(datas)
    S = [series(d) for d in datas]
    files = []
    for name, f in (("fig4_paths_W.png", fig_paths_W), ("fig5_paths_C.png", fig_paths_C),
                    ("fig6_time_W.png", fig_time_W), ("fig7_time_C.png", fig_time_C),
                    ("fig8_wrench.png", fig_wrench)):
        f(plt, S, labels, out / name)
        files.append(out / name)
    if len(datas) >= 2:
        fig_radar(plt, metrics, labels, out / "fig9_radar.png")
        fig_table1(plt, metrics, labels, out / "table1.png")
        files += [out / "fig9_radar.png", out / "table1.png"]
    return files
