"""Plot docs/figures/learning_curve.csv (rows: recipe, samples, keypoint errors, REP-5px) as a PNG.

    python tools/plot_learning_curve.py docs/figures/learning_curve.csv docs/figures/learning_curve.png

Left: median keypoint error of the held-out foreground cells (px) against training samples, log
scale, with the 6 px goal; right: B-10 and oracle REP-5px (%). One line per recipe.
"""

from __future__ import annotations

import csv
import sys
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(csv_path: str, png_path: str) -> None:
    rows: dict[str, list[dict[str, float]]] = defaultdict(list)
    with open(csv_path, newline="") as f:
        for row in csv.DictReader(f):
            rows[row["recipe"]].append({k: float(v) for k, v in row.items() if k != "recipe"})
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 6))
    for i, (recipe, points) in enumerate(rows.items()):
        points.sort(key=lambda p: p["samples"])
        samples, colour = [p["samples"] for p in points], f"C{i}"  # one colour per recipe in both panels
        left.plot(samples, [p["kp_err_px_median"] for p in points], "o-", color=colour, label=recipe)
        right.plot(samples, [p["B-10 REP-5px"] for p in points], "o-", color=colour, label=f"{recipe}: B-10")
        right.plot(samples, [p["oracle REP-5px"] for p in points], "x--", color=colour, label=f"{recipe}: oracle")
    left.axhline(6.0, color="grey", linestyle=":", label="goal (6 px)")
    left.set(xscale="log", xlabel="training samples", ylabel="median keypoint error (px)", ylim=(0, None))
    right.set(xscale="log", xlabel="training samples", ylabel="REP-5px (%)", ylim=(0, 100))
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.15))  # below: the curves stay visible
    fig.suptitle("held-out heavy-occlusion split (100 images), authors' thresholds")
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2])
