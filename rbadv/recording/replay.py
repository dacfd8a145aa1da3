"""Read a ``.rrd`` or ``.mcap`` log back: summary text, trajectory plots, re-logging to rerun."""
from __future__ import annotations

from pathlib import Path

from rbadv.recording.schema import LogContents

MCAP_MAGIC = b"\x89MCAP0\r\n"


def log_format(path) -> str:
    """"mcap" or "rrd", from the file's first bytes (MCAP magic) or else its suffix."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: {str(p)!r} is not a file (allowed: an existing .rrd or .mcap file)")
    with open(p, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head == MCAP_MAGIC:
        return "mcap"
    if p.suffix == ".rrd":
        return "rrd"
    raise ValueError(f"path: {str(p)!r} is neither an MCAP file nor a .rrd recording")


def read_rrd(path) -> LogContents:
    """Read a rerun recording (see ``rbadv.recording.rrd.read_rrd``)."""
    from rbadv.recording.rrd import read_rrd as _read

    return _read(path)


def read_mcap(path) -> LogContents:
    """Read an MCAP file (see ``rbadv.recording.mcap_log.read_mcap``)."""
    from rbadv.recording.mcap_log import read_mcap as _read

    return _read(path)


def read_log(path) -> LogContents:
    """Read either format into ``LogContents`` (FEM and rigid trajectories, metadata)."""
    return read_mcap(path) if log_format(path) == "mcap" else read_rrd(path)


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:+.4f}" for x in v) + ")"


def summarize(lc: LogContents) -> str:
    """Human-readable summary: bodies, samples, time span, com start/end, diagnostics ranges."""
    lines = [f"{lc.path}: {lc.format}{' (truncated: complete prefix only)' if lc.truncated else ''}"]
    md = {k: v for k, v in lc.metadata.items() if k != "versions"}
    if md:
        lines.append("metadata: " + ", ".join(f"{k}={v}" for k, v in md.items()))
    if "versions" in lc.metadata:
        lines.append("versions: " + ", ".join(f"{k} {v}" for k, v in lc.metadata["versions"].items()))
    for key, t in lc.fem.items():
        s = t.num_samples
        lines.append(f"FEM {key!r}: {len(t.body_names)} bodies, {t.positions.shape[1]} vertices, {len(t.tets)} tets, "
                     f"{s} samples, t = {t.times[0]:.4f} .. {t.times[-1]:.4f} s")
        for b, name in enumerate(t.body_names):
            com = t.centre_of_mass(b)
            lines.append(f"  body {name}: com start {_vec(com[0])} m, end {_vec(com[-1])} m")
        for name, v in t.diagnostics.items():
            if len(v):
                lines.append(f"  {name}: min {v.min():.6g}, max {v.max():.6g}, mean {v.mean():.6g} over {len(v)} steps")
        if t.obstacles:
            lines.append("  obstacles: " + ", ".join(f"{o['name']} ({o['kind']})" for o in t.obstacles))
    for key, r in lc.rigid.items():
        lines.append(f"rigid {key!r} ({r.source or '?'}, body {r.name}): {len(r.times)} samples, "
                     f"t = {r.times[0]:.4f} .. {r.times[-1]:.4f} s")
        lines.append(f"  com start {_vec(r.com[0])} m, end {_vec(r.com[-1])} m")
    if not lc.fem and not lc.rigid:
        lines.append("no trajectories")
    return "\n".join(lines)


def plot_log(lc: LogContents, out) -> Path:
    """PNG of com x/y/z against time for every FEM body and rigid trajectory, and each diagnostic."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    diag_names = sorted({n for t in lc.fem.values() for n in t.diagnostics})
    panels = 3 + len(diag_names)
    cols = 2 if panels > 3 else 1
    rows = -(-panels // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 2.6 * rows), squeeze=False)
    ax = axes.ravel()
    for a in range(3):
        for key, t in lc.fem.items():
            for b, name in enumerate(t.body_names):
                ax[a].plot(t.times, t.centre_of_mass(b)[:, a], label=f"fem {key}/{name}")
        for key, r in lc.rigid.items():
            ax[a].plot(r.times, r.com[:, a], "--", label=key)
        ax[a].set_ylabel(f"com {'xyz'[a]} [m]")
        ax[a].set_xlabel("time [s]")
        ax[a].grid(alpha=0.3)
    if lc.fem or lc.rigid:
        ax[0].legend(fontsize=7)
    for i, name in enumerate(diag_names):
        axi = ax[3 + i]
        for key, t in lc.fem.items():
            if name in t.diagnostics:
                v = t.diagnostics[name]
                axi.plot(t.times[1:], v, label=key)
                if name.startswith(("min_distance", "residual", "moment")) and (v > 0).all():
                    axi.set_yscale("log")
        axi.set_ylabel(name)
        axi.set_xlabel("time [s]")
        axi.grid(alpha=0.3)
    for j in range(panels, len(ax)):
        ax[j].axis("off")
    fig.suptitle(Path(lc.path).name, fontsize=9)
    fig.tight_layout()
    from rbadv.recording.atomic import savefig

    out = savefig(fig, Path(out), dpi=100)
    plt.close(fig)
    return out


def relog_rrd(lc: LogContents, out) -> Path:
    """Write what a log holds to a rerun recording (e.g. an MCAP file for the rerun viewer)."""
    from rbadv.recording.rrd import write_rrd

    return write_rrd(out, lc.fem, lc.rigid, material_colors=lc.material_colors or None,
                     rigid_meshes=lc.rigid_meshes, metadata=lc.metadata,
                     recording_name=f"replay of {Path(lc.path).name}")


__all__ = ["log_format", "read_log", "read_rrd", "read_mcap", "summarize", "plot_log", "relog_rrd"]
