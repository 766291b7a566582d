"""`capsprep show`: one sample's layers as a grid (layers x timesteps) with its path drawn over."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.layers import composite
from capsprep.pipeline.store import layout
from capsprep.pipeline.store.location import save_figure
from capsprep.pipeline.store.readers import open_store, read_rows


def show_sample(out, split: str, row: int | None = None, token: str | None = None, png: Path | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grp, index = open_store(out, split)
    if token is not None:
        hit = index[(index.entry == token) | (index.sample_token == token)]
        if hit.empty:
            raise CapsprepError(f"no sample {token!r} in {split}")
        row = int(hit.row.iloc[0])
    row = 0 if row is None else row
    if row >= len(index):
        raise CapsprepError(f"--index {row} is out of range: {split} has {len(index)} samples")
    info = index.iloc[row]
    layers, target, states = (read_rows(grp, k, row, row + 1)[0] for k in ("layers", "target", "states"))
    names = grp.attrs["layer_names"]
    ppm = grp.attrs["out_px"] / (2 * grp.attrs["extent_m"])
    t, nl = layers.shape[:2]
    fig, axes = plt.subplots(nl, t + 1, figsize=(2.0 * (t + 1), 2.0 * nl), squeeze=False)
    for i in range(nl):
        for j in range(t):
            ax = axes[i, j]
            ax.imshow(layers[j, i], cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([]), ax.set_yticks([])
            if i == 0:
                ax.set_title(f"t{j - t + 1}" if j < t - 1 else "t (now)", fontsize=8)
            if j == 0:
                ax.set_ylabel(names[i], fontsize=8)
    # Overlay: every layer of the current step in colour, past (from velocities) and future path.
    ax = axes[0, t]
    ax.imshow(composite(layers[-1], names))
    c = layers.shape[-1] / 2 - 0.5
    fut = np.vstack([[0, 0], target])
    ax.plot(c + fut[:, 0] * ppm, c - fut[:, 1] * ppm, "r.-", lw=1, ms=3, label="future (6 s)")
    ax.set_xlim(-0.5, layers.shape[-1] - 0.5), ax.set_ylim(layers.shape[-1] - 0.5, -0.5)
    ax.set_title("now + future", fontsize=8), ax.legend(fontsize=6, loc="lower right")
    for i in range(1, nl):
        axes[i, t].axis("off")
    text = (f"{info.entry[:8]}...\n{info.scene_name} {info.map_name}\n"
            f"speed {np.hypot(*states[-1, :2]):.1f} m/s\nmap_issue: {info.map_issue or 'none'}")
    if nl > 1:
        axes[1, t].text(0, 0.5, text, fontsize=7, transform=axes[1, t].transAxes, va="center")
    else:  # one layer: no free panel below the overlay
        ax.set_xlabel(text, fontsize=6)
    fig.tight_layout()
    png = Path(png) if png else layout.picture(out, split, row)
    save_figure(fig, png)
    return png
