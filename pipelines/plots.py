"""The reports' figures: matplotlib, drawn off-screen, returned as `data:image/png;base64,…` URIs.

Every function takes plain data (lists of dicts, floats) and returns a URI that an <img> tag
embeds, so a report is one self-contained file.  No pyplot (no global state), no timestamps in
the PNG: the same data gives the same bytes, so writing a report twice gives the same file.
"""

from __future__ import annotations

import base64
import io
import math
from collections.abc import Mapping, Sequence

from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from pipelines.formatting import is_number

#: Metrics on the test split, in the order the reports show them: key -> (label, lower_is_better).
METRICS: dict[str, tuple[str, bool]] = {
    "l_brdf": ("L_BRDF (Eq. 3)", True),
    "angular_deg": ("normals: angular error (°)", True),
    "rough_l1": ("roughness: L1", True),
    "spec_l1": ("specular: L1", True),
    "rough_rho": ("roughness: Pearson ρ", False),
    "spec_rho": ("specular: Pearson ρ", False),
    "artifact_rate": ("artifact rate (fraction of maps)", True),
    "pearson_sigma_lbrdf": ("Pearson r (σ_BRDF, L_BRDF)", False),
}

_DPI = 100
_PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
            "#7f7f7f", "#bcbd22", "#17becf", "#393b79", "#637939", "#8c6d31", "#843c39",
            "#7b4173", "#3182bd"]
#: The paper's 14 families, so each keeps its colour in every plot of every report.
_FAMILY_ORDER = ["crepe", "jacquard", "pile", "plain", "satin", "twill", "fleece", "french_terry",
                 "interlock", "jersey", "milano", "pique", "rib", "leather"]
#: One colour per family, in _FAMILY_ORDER: 14 colours at least 29 CIE76 ΔE apart (the strategies'
#: tab10-and-darker palette above had pairs 12 apart: twill's brown and leather's maroon read as one),
#: then a few more for families outside the paper's.
FAMILY_PALETTE = ["#e6194b", "#3cb44b", "#ffe119", "#4363d8", "#f58231", "#911eb4", "#42d4f4",
                  "#f032e6", "#bfef45", "#469990", "#9a6324", "#800000", "#808000", "#000075",
                  "#a9a9a9", "#fabed4", "#dcbeff", "#aaffc3"]
#: Markers by the family's group, so that a family reads by shape as well as colour.
_GROUP_MARKERS = {"woven": "o", "knit": "s", "leather": "D"}
_KNITS = {"fleece", "french_terry", "interlock", "jersey", "milano", "pique", "rib"}


def family_color(family: str, known: Sequence[str] = ()) -> str:
    """A fixed colour per family (the paper's 14 first, then others in the order given)."""
    order = _FAMILY_ORDER + [f for f in sorted(known) if f not in _FAMILY_ORDER]
    i = order.index(family) if family in order else len(order) + sum(map(ord, family))
    return FAMILY_PALETTE[i % len(FAMILY_PALETTE)]


def family_marker(family: str) -> str:
    """The marker of a family's group: ○ woven, □ knit, ◇ leather (others: ○)."""
    group = "knit" if family in _KNITS else "leather" if family == "leather" else "woven"
    return _GROUP_MARKERS[group]


def strategy_color(i: int) -> str:
    return _PALETTE[i % len(_PALETTE)]


def _figure(width: float, height: float, *, layout: str | None = "constrained") -> Figure:
    return Figure(figsize=(width, height), dpi=_DPI, layout=layout)


def _uri(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, metadata={"Software": None})
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def png_uri(data: bytes) -> str:
    """An already-encoded PNG (a thumbnail) as a data URI."""
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def is_random(name: str) -> bool:
    """Whether a series is the random strategy's (an experiment's "random", a campaign's "x (random)")."""
    return name == "random" or name.endswith("(random)")


def budget_panels(series: Mapping[str, Sequence[Mapping]], *, metrics: Sequence[str] = tuple(METRICS),
                  highlight: str | None = None) -> list[dict]:
    """What each panel of `budget_curves` draws, as data: per metric with a number, its label, the
    series' lines (random's marked), the trivial predictor's line (of the highlighted series, else
    the first that has one: the `trivial_{metric}` of each point), the no-correlation line of a
    correlation (0: what a constant map or a random ranking scores) and an honest y-range: from 0
    (or below, for a negative correlation) to above the largest value drawn, so a 2% change is 2%
    of the panel, not all of it.  Empty where no round has a test number: nothing to draw."""
    panels = []
    for m in metrics:
        label, lower = METRICS.get(m, (m, True))
        lines = []
        for name, pts in series.items():
            xy = [(p["budget"], p["test"][m]) for p in pts if is_number(p.get("test", {}).get(m))]
            if xy:
                lines.append({"name": name, "x": [x for x, _ in xy], "y": [y for _, y in xy],
                              "bold": highlight is None or name == highlight, "random": is_random(name)})
        if not lines:
            continue
        trivial = None
        for name in ([highlight] if highlight in series else []) + list(series):
            xy = [(p["budget"], p["test"][f"trivial_{m}"]) for p in series[name]
                  if is_number(p.get("test", {}).get(f"trivial_{m}"))]
            if xy:
                trivial = {"name": name, "x": [x for x, _ in xy], "y": [y for _, y in xy]}
                break
        values = [y for line in lines for y in line["y"]] + (trivial["y"] if trivial else [])
        lo, hi = min(0.0, min(values)), max(0.0, max(values))
        if not lower:  # a correlation: its whole scale where it is near it
            lo, hi = max(lo, -1.0), min(max(hi, 0.1), 1.0)
        pad = 0.08 * (hi - lo) if hi > lo else 1.0
        panels.append({"metric": m, "label": label, "lower": lower, "lines": lines, "trivial": trivial,
                       "zero_line": not lower, "ylim": (lo - (pad if lo < 0 else 0.0), hi + pad)})
    return panels


def budget_curves(series: Mapping[str, Sequence[Mapping]], *, metrics: Sequence[str] = tuple(METRICS),
                  highlight: str | None = None, marker_budget: float | None = None) -> str | None:
    """Small multiples: each test metric against budget (%), one line per series (strategy), with
    the trivial predictor's line and an honest y-range (`budget_panels`).  None where no round
    has a test number (the report says so in words: a blank image says nothing).

    series: name -> [{"budget": pct, "n_train": int, "test": {metric: value}}] in budget order.
    """
    panels = budget_panels(series, metrics=metrics, highlight=highlight)
    if not panels:
        return None
    cols = 3 if len(panels) > 4 else max(1, min(2, len(panels)))
    rows = max(1, math.ceil(len(panels) / cols))
    height = 2.9 * rows + 0.5
    fig = _figure(4.0 * cols, height, layout=None)  # a fixed grid: constrained layout costs 2x here
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.45 / height + 0.02, top=1 - 0.75 / height,
                        wspace=0.28, hspace=0.55 if rows > 1 else 0.3)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    colours = {name: strategy_color(i) for i, name in enumerate(series)}
    legend: dict[str, object] = {}
    for ax, panel in zip(axes, panels):
        for line in panel["lines"]:
            bold = line["bold"]
            (h,) = ax.plot(line["x"], line["y"], marker="o", ms=4 if bold else 3, lw=2.2 if bold else 1.2,
                           alpha=1.0 if bold else 0.75, color="#222" if line["random"] else colours[line["name"]],
                           ls="--" if line["random"] else "-", label=line["name"],
                           zorder=3 if line["name"] == highlight else 2)
            legend.setdefault(line["name"], h)
        if panel["trivial"]:
            (h,) = ax.plot(panel["trivial"]["x"], panel["trivial"]["y"], color="#b42318", lw=1.3, ls=(0, (4, 2)),
                           marker="x", ms=4, label="trivial predictor", zorder=1)
            legend.setdefault("trivial predictor", h)
        if panel["zero_line"]:
            h = ax.axhline(0.0, color="#b42318", lw=1.0, ls=":", label="no correlation (0)", zorder=1)
            legend.setdefault("no correlation (0)", h)
        if marker_budget is not None:
            ax.axvline(marker_budget, color="#999", lw=0.8, ls=":")
        ax.set_title(f"{panel['label']} ({'lower' if panel['lower'] else 'higher'} is better)", fontsize=9)
        ax.set_xlabel("budget (% of pool measured)", fontsize=8)
        ax.set_xlim(0, 105)
        ax.set_ylim(*panel["ylim"])
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    fig.legend(list(legend.values()), list(legend), loc="upper center", ncol=min(6, len(legend)), fontsize=9,
               frameon=False)
    return _uri(fig)


def sigma_vs_error(points: Sequence[Mapping], *, r: float | None, sparsification: Mapping | None = None,
                   ause: float | None = None, ause_random: float | None = None) -> str:
    """Scatter of σ_BRDF against L_BRDF over the test materials, coloured by family; with the
    `sparsification` curves ({"fraction", "sigma", "oracle"}), their plot beside it."""
    fig = _figure(11.5 if sparsification else 6.0, 4.2)
    axes = fig.subplots(1, 2 if sparsification else 1, squeeze=False).ravel()
    _scatter_sigma_error(axes[0], points, r=r)
    if sparsification:
        _sparsification(axes[1], sparsification, ause=ause, ause_random=ause_random)
    return _uri(fig)


def _scatter_sigma_error(ax, points: Sequence[Mapping], *, r: float | None) -> None:
    families = sorted({p["family"] for p in points})
    for fam in families:
        pts = [p for p in points if p["family"] == fam and is_number(p.get("sigma_brdf"))
               and is_number(p.get("l_brdf"))]
        ax.scatter([p["sigma_brdf"] for p in pts], [p["l_brdf"] for p in pts], s=24, marker=family_marker(fam),
                   color=family_color(fam, families), label=fam, edgecolors="#333", linewidths=0.4)
    title = "test materials: uncertainty against error"
    if r is not None and math.isfinite(r):
        title += f"  (Pearson r = {r:.3f})"
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("σ_BRDF (log, Eq. 2)", fontsize=9)
    ax.xaxis.set_major_locator(MaxNLocator(6))
    ax.set_ylabel("L_BRDF (Eq. 3)", fontsize=9)
    ax.grid(alpha=0.3)
    if families:
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)


def _sparsification(ax, curves: Mapping, *, ause: float | None, ause_random: float | None) -> None:
    """The sparsification curve by σ_BRDF, the oracle's (by the true error) and a random ranking's
    (flat at the mean error); AUSE is the area between the first two."""
    x = [100 * f for f in curves["fraction"]]
    ax.fill_between(x, curves["oracle"], curves["sigma"], color=_PALETTE[0], alpha=0.15, lw=0)
    ax.plot(x, curves["sigma"], color=_PALETTE[0], lw=2, label="removing the highest σ_BRDF first")
    ax.plot(x, curves["oracle"], color="#333", lw=1.4, ls="--", label="oracle: removing the largest error first")
    ax.axhline(curves["oracle"][0], color="#999", lw=1.2, ls=":", label="random order (expected)")
    title = "sparsification"
    if is_number(ause):
        title += f": AUSE {ause:.3g}" + (f" (random {ause_random:.3g})" if is_number(ause_random) else "")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("test materials removed (%)", fontsize=9)
    ax.set_ylabel("mean L_BRDF of the rest", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, frameon=False, loc="best")


def reliability(test: Sequence[Mapping], validation: Sequence[Mapping], curve: Mapping[str, Sequence[float]],
                bins: Sequence[Mapping], *, level: float) -> str:
    """σ_BRDF read as an expected error: the calibration (`curve`: "sigma", "expected", "low",
    "high") fitted on the `validation` points, the test materials against it, and the test
    split's observed mean L_BRDF per σ-bin beside the expected one."""
    fig = _figure(6.4, 4.2)
    ax = fig.subplots()
    ax.fill_between(curve["sigma"], curve["low"], curve["high"], color=_PALETTE[0], alpha=0.15, lw=0,
                    label=f"{level:.0%} interval")
    ax.plot(curve["sigma"], curve["expected"], color=_PALETTE[0], lw=2, label="expected L_BRDF")
    for pts, style in ((validation, dict(marker="s", color="#333", label="validation (fitted on)")),
                       (test, dict(marker="o", color=_PALETTE[1], label="test materials"))):
        pts = [p for p in pts if is_number(p.get("sigma_brdf")) and is_number(p.get("l_brdf"))]
        ax.scatter([p["sigma_brdf"] for p in pts], [p["l_brdf"] for p in pts], s=20, edgecolors="white",
                   linewidths=0.4, **style)
    for b in bins:
        ax.plot([b["sigma_low"], b["sigma_high"]], [b["observed"]] * 2, color=_PALETTE[1], lw=2.5, alpha=0.8)
    ax.set_yscale("log")
    ax.set_title("σ_BRDF as an expected error (bars: test mean per σ-bin)", fontsize=10)
    ax.set_xlabel("σ_BRDF (log, Eq. 2)", fontsize=9)
    ax.set_ylabel("L_BRDF (log)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, frameon=False, loc="best")
    return _uri(fig)


def family_bars(rows: Sequence[Mapping]) -> str:
    """Per family (one row each): mean L_BRDF, mean angular error and mean σ_BRDF, as bars.

    rows: [{"family", "n", "l_brdf", "angular_deg", "sigma_brdf"}] over the test split.
    """
    panels = [("l_brdf", "mean L_BRDF"), ("angular_deg", "mean angular error (°)"),
              ("sigma_brdf", "mean σ_BRDF (log)")]
    fig = _figure(12.0, 1.2 + 0.28 * max(3, len(rows)))
    axes = fig.subplots(1, len(panels), squeeze=False, sharey=True).ravel()
    names = [r["family"] for r in rows]
    ys = list(range(len(rows)))[::-1]  # first family on top
    for ax, (key, label) in zip(axes, panels):
        vals = [float(r[key]) if is_number(r.get(key)) else math.nan for r in rows]
        base = 0.0
        if key == "sigma_brdf" and any(is_number(v) for v in vals):
            # log σ is negative: bars grow from just left of the lowest family, so differences show
            lo = min(v for v in vals if is_number(v))
            hi = max(v for v in vals if is_number(v))
            base = lo - (0.15 * (hi - lo) if hi > lo else 0.5)
            ax.set_xlim(base, hi + (0.05 * (hi - lo) if hi > lo else 0.1))
        ax.barh(ys, [v - base for v in vals], left=base, height=0.7,
                color=[family_color(n, names) for n in names])
        ax.set_title(label, fontsize=9)
        ax.tick_params(labelsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=4))  # a narrow σ range gave 6 long labels that overlapped
        ax.ticklabel_format(axis="x", useOffset=False)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(ys, [f"{n} ({r['n']})" for n, r in zip(names, rows)], fontsize=8)
    return _uri(fig)


def embedding_map(points: Sequence[Mapping], *, method: str = "pca") -> str:
    """The pool (and test split) in the model's feature space, by family; picks ringed in black."""
    fig = _figure(8.0, 5.4)
    ax = fig.subplots()
    families = sorted({p["family"] for p in points})
    for fam in families:
        pts = [p for p in points if p["family"] == fam]
        pool = [p for p in pts if p.get("split", "pool") == "pool"]
        test = [p for p in pts if p.get("split") == "test"]
        ax.scatter([p["x"] for p in pool], [p["y"] for p in pool], s=20, marker=family_marker(fam),
                   color=family_color(fam, families), label=fam, alpha=0.9, edgecolors="#333", linewidths=0.3)
        if test:
            ax.scatter([p["x"] for p in test], [p["y"] for p in test], s=20, marker=family_marker(fam),
                       facecolors="none", edgecolors=family_color(fam, families), linewidths=1.2)
    picked = [p for p in points if p.get("picked")]
    if picked:
        ax.scatter([p["x"] for p in picked], [p["y"] for p in picked], s=90, facecolors="none",
                   edgecolors="black", linewidths=1.4, label="picked this round")
    ax.set_title(f"materials in the model's feature space ({method.upper()} of bottleneck embeddings)\n"
                 "○ woven, □ knit, ◇ leather; hollow: test split", fontsize=9)
    ax.set_xlabel("component 1", fontsize=8)
    ax.set_ylabel("component 2", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.25)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    return _uri(fig)


def training_series(curve: Sequence[Mapping], val: Sequence[Mapping] = ()) -> list[dict]:
    """What `training_curve` draws, as data: each training loss logged (`loss_g`, its terms), the
    sum of the per-map L1 terms (`l1_*`) where they were logged, and the validation L1 (the sum of
    the per-map L1 on the held-out materials, `validate`'s `l1`) on the same scale beside it."""
    keys = sorted({k for row in curve for k, v in row.items() if k != "step" and is_number(v)})
    out = [{"name": k, "x": [r["step"] for r in curve if is_number(r.get(k))],
            "y": [r[k] for r in curve if is_number(r.get(k))], "kind": "train"} for k in keys]
    l1 = [k for k in keys if k.startswith("l1_")]
    if l1 and val:
        rows = [r for r in curve if all(is_number(r.get(k)) for k in l1)]
        out.append({"name": "training L1 (sum over maps)", "x": [r["step"] for r in rows],
                    "y": [sum(r[k] for k in l1) for r in rows], "kind": "train_l1"})
    rows = [r for r in val if is_number(r.get("l1")) and is_number(r.get("step"))]
    if rows:
        out.append({"name": "validation L1 (sum over maps)", "x": [r["step"] for r in rows],
                    "y": [r["l1"] for r in rows], "kind": "validation"})
    return out


def training_curve(curve: Sequence[Mapping], *, val: Sequence[Mapping] = (), checkpoint_step: int | None = None) -> str:
    """Every loss recorded in the training curve against the step, the validation curve (`val`:
    the trainer's validation rows) and the step of the checkpoint the round kept."""
    lines = training_series(curve, val)
    fig = _figure(8.0, 3.4)
    ax = fig.subplots()
    i = 0
    for line in lines:
        if line["kind"] == "validation":
            ax.plot(line["x"], line["y"], color="#111", lw=2.0, ls="--", marker="o", ms=4, label=line["name"])
        elif line["kind"] == "train_l1":
            ax.plot(line["x"], line["y"], color="#111", lw=2.0, label=line["name"])
        else:
            ax.plot(line["x"], line["y"], lw=1.2, color=strategy_color(i), alpha=0.8, label=line["name"])
            i += 1
    if checkpoint_step is not None:
        ax.axvline(checkpoint_step, color="#b42318", lw=1.4, ls=":", label=f"the round's model (step {checkpoint_step})")
    values = [y for line in lines for y in line["y"]]
    log = bool(values) and min(values) > 0
    if log:
        ax.set_yscale("log")  # the terms differ by orders of magnitude
    ax.set_xlabel("training step", fontsize=9)
    ax.set_ylabel("loss" + (" (log scale)" if log else ""), fontsize=9)
    ax.set_title("training curve" + (" and validation" if any(line["kind"] == "validation" for line in lines) else ""),
                 fontsize=10)
    ax.grid(alpha=0.3)
    if lines or checkpoint_step is not None:
        ax.legend(fontsize=8, frameon=False, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return _uri(fig)
