"""`report.md` of a Table II / Fig. 4 reproduction, written from its `results.json`.

Table II side by side (our rows as mean ± sample standard deviation over the seeds, the paper's for
reference): Accuracy, Completeness, both directions of the 2 cm completion ratio, Chamfer-L1, F-scores at
1, 2 and 5 mm, the tip error (median and worst over the test configurations) and the mask metrics; then,
for SoftNeRF against every other row, Welch's t-test over the seeds per metric, and sentences made from
those numbers alone (`comparisons`): a difference is called better or worse only at p <= `ALPHA`, else
"not distinguishable at n=N" (always so with one seed). Then the budget, the measured times, Fig. 4 (the
mean over the seeds with a min-max band), the shape pictures, the command, the machine and the code's
commit, said plainly when the tree had uncommitted changes. Every number is read from `results.json`
(whose per-seed values are those of each run's `eval_test/metrics.json`), none typed in.

Per-seed values follow the convention of metrics.json: null in a 3D metric is inf (every configuration's
mesh empty, or for the worst tip error one of them), null in a mask metric is "not measured" (views 0);
a key absent from a row's table is not measured. The harness's test configurations always have ground
truth, so a 3D metric is never "not measured" there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from softnerf.eval.metrics import HIGHER_IS_BETTER, MASK_KEYS
from softnerf.eval.plots import save_figure
from softnerf.eval.report import DIRTY_SUFFIX, format_value, markdown_table
from softnerf.model.methods.trbst import FAITHFUL_TRAIN
from softnerf.utils import atomic_write_text

ROW_LABELS = {
    "trbst_faithful": "TRBST (released code)",
    "trbst": "TRBST (baseline)",
    "softnerf_no_error_guide": "w/o error-guide",
    "softnerf": "SoftNeRF",
}
SHORT_LABELS = {"trbst": "TRBST", "trbst_faithful": "TRBST (released)"}  # in running text
ROW_COLORS = {
    "trbst_faithful": "tab:purple",
    "trbst": "tab:red",
    "softnerf_no_error_guide": "tab:orange",
    "softnerf": "tab:blue",
}
ROW_NOTES = {
    "trbst_faithful": "TRBST as its released code (H-Y-H-Y-H/SelfSimRobot) does it: its layers, inputs, "
    "raw value and relu density, MSE, sampling, Adam at 5e-4 with a centre crop for 200 steps, a dead "
    "field re-drawn at initialisation and restarted during training, its rate cut tenfold on a plateau of "
    "the validation loss (validated on training images), an early stop after more than 100 validations "
    "without a new best; its level from the training masks. Not reproduced "
    "(`TRBSTConfig.faithful`): whole-image batches{rays}{patience}.",
    "trbst": "TRBST runs here with two changes of ours, without which it learned nothing at this budget: "
    "softplus for relu in its density, and the BCE silhouette loss of Eq. 8 for its MSE (`TRBSTConfig`).",
}
PAPER_TABLE2 = {
    # Table II of the paper (simulation): Accuracy (cm), Completeness (cm), Completion ratio (%).
    "trbst": {"accuracy_cm": 0.314, "completeness_cm": 0.915, "completion_ratio_2cm": 90.112},
    "softnerf_no_error_guide": {
        "accuracy_cm": 0.232,
        "completeness_cm": 0.803,
        "completion_ratio_2cm": 93.732,
    },
    "softnerf": {"accuracy_cm": 0.241, "completeness_cm": 0.766, "completion_ratio_2cm": 95.375},
}
TABLE_COLUMNS = (
    # (table key, header, decimals)
    ("accuracy_cm", "Acc. (cm) ↓", 3),
    ("completeness_cm", "Comp. (cm) ↓", 3),
    ("completion_ratio_2cm", "Ratio 2 cm gt→pred (%) ↑", 3),
    ("completion_ratio_2cm_pred_to_gt", "Ratio 2 cm pred→gt (%) ↑", 3),
    ("chamfer_l1_cm", "Chamfer-L1 (cm) ↓", 3),
    ("fscore_1mm", "F@1mm (%) ↑", 2),
    ("fscore_2mm", "F@2mm (%) ↑", 2),
    ("fscore_5mm", "F@5mm (%) ↑", 2),
    ("tip_error_median_mm", "tip median (mm) ↓", 2),
    ("tip_error_worst_mm", "tip worst (mm) ↓", 2),
    ("mask_mse", "mask MSE ↓", 5),
    ("mask_iou", "mask IoU (%) ↑", 2),
)
TABLE_KEYS = tuple(k for k, _, _ in TABLE_COLUMNS)
# table key -> (summary of metrics.json, its key): the tip error over the configurations, the rest means
TABLE_SOURCES = {
    **{k: ("mean", k) for k in TABLE_KEYS},
    "tip_error_median_mm": ("median", "tip_error_mm"),
    "tip_error_worst_mm": ("worst", "tip_error_mm"),
}
LOWER_IS_BETTER = frozenset(k for k in TABLE_KEYS if TABLE_SOURCES[k][1] not in HIGHER_IS_BETTER)
SHORT_NAMES = {
    "accuracy_cm": "Acc.",
    "completeness_cm": "Comp.",
    "completion_ratio_2cm": "ratio gt→pred",
    "completion_ratio_2cm_pred_to_gt": "ratio pred→gt",
    "chamfer_l1_cm": "Chamfer-L1",
    "fscore_1mm": "F@1mm",
    "fscore_2mm": "F@2mm",
    "fscore_5mm": "F@5mm",
    "tip_error_median_mm": "tip median",
    "tip_error_worst_mm": "tip worst",
    "mask_mse": "mask MSE",
    "mask_iou": "mask IoU",
}
ALPHA = 0.05  # a difference is claimed only at p <= ALPHA (two-sided Welch's t-test over the seeds)
REFERENCE_ROW = "softnerf"  # the row every other row is compared with
BAND = "min-max over the seeds"  # the Fig. 4 band


def label(row: str) -> str:
    return ROW_LABELS.get(row, row)


# ---------------------------------------------------------------- per-seed values
def table_values(metrics_doc: Mapping[str, Any]) -> dict[str, float | None]:
    """A run's table values from its eval_test/metrics.json (`TABLE_SOURCES`), nulls kept as they are
    (see the module docstring); a key whose summary is absent is left out."""
    out = {}
    for key, (summary, name) in TABLE_SOURCES.items():
        if summary in metrics_doc and name in metrics_doc[summary]:
            out[key] = metrics_doc[summary][name]
    return out


def decode(key: str, raw: float | None) -> float | None:
    """A stored per-seed value as a number: null is inf for a 3D metric, None (not measured) for a mask
    metric."""
    if raw is None:
        return None if key in MASK_KEYS else math.inf
    return float(raw)


def row_values(row: Mapping[str, Any], key: str) -> list[float | None]:
    """The per-seed values of one table key of one row of results["methods"] (seed order)."""
    table = row.get("table", {})
    if key not in table:
        return [None] * len(row.get("seeds", []))
    return [decode(key, v) for v in table[key]]


@dataclass(frozen=True)
class SeedStats:
    """One metric of one row over its seeds: `n` measured values (inf included), their mean (inf when
    any is inf, NaN when none), the sample standard deviation (ddof 1; None below 2 values or with an
    inf), the least and largest value and how many are inf."""

    values: tuple[float, ...]
    n: int
    mean: float
    std: float | None
    low: float
    high: float
    n_inf: int

    def to_dict(self) -> dict[str, Any]:
        return {"n": self.n, "mean": self.mean, "std": self.std, "min": self.low, "max": self.high,
                "inf": self.n_inf}  # fmt: skip


def seed_stats(values: Sequence[float | None]) -> SeedStats:
    """Mean, sample std, min and max of the measured (not None) values; see `SeedStats`."""
    v = tuple(float(x) for x in values if x is not None and not math.isnan(float(x)))
    if not v:
        return SeedStats((), 0, math.nan, None, math.nan, math.nan, 0)
    arr = np.asarray(v, dtype=np.float64)
    n_inf = int(np.isinf(arr).sum())
    mean = float(arr.mean()) if n_inf == 0 else math.inf
    std = float(arr.std(ddof=1)) if len(v) >= 2 and n_inf == 0 else None
    return SeedStats(v, len(v), mean, std, float(arr.min()), float(arr.max()), n_inf)


def format_stats(s: SeedStats, decimals: int = 3) -> str:
    """ "mean ± std" (n >= 2), the value (n = 1), "inf" or "inf (k of n seeds)", "–" (not measured)."""
    if s.n == 0:
        return "–"
    if s.n_inf:
        return "inf" if s.n_inf == s.n else f"inf ({s.n_inf} of {s.n} seeds)"
    if s.std is None:
        return format_value(s.mean, decimals)
    return f"{s.mean:.{decimals}f} ± {s.std:.{decimals}f}"


def welch(a: Sequence[float], b: Sequence[float]) -> dict[str, float] | None:
    """Welch's two-sided t-test of two samples (at least 2 finite values each): {"t", "df", "p"}, the
    degrees of freedom Welch-Satterthwaite's; None when it cannot be run (fewer than 2 values, an inf).
    Two samples without spread: p 1 if their means are equal, else None (no spread to judge by)."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.size < 2 or y.size < 2 or not (np.isfinite(x).all() and np.isfinite(y).all()):
        return None
    vx, vy = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    if vx + vy == 0:
        return {"t": 0.0, "df": math.nan, "p": 1.0} if x.mean() == y.mean() else None
    res = stats.ttest_ind(x, y, equal_var=False)
    df = (vx + vy) ** 2 / (vx**2 / (x.size - 1) + vy**2 / (y.size - 1))
    return {"t": float(res.statistic), "df": float(df), "p": float(res.pvalue)}


def _n_text(na: int, nb: int) -> str:
    return f"n={na}" if na == nb else f"n={na} vs {nb}"


def compare(key: str, a: Sequence[float | None], b: Sequence[float | None]) -> dict[str, Any]:
    """Row a against row b on one metric: {"key", "a", "b" (`SeedStats`), "difference" (mean a - mean
    b), "test" (`welch` or None), "verdict": "better" / "worse" (a against b, at p <= ALPHA) or
    "not distinguishable", "reason" (why not, in words)}."""
    sa, sb = seed_stats(a), seed_stats(b)
    diff = sa.mean - sb.mean if math.isfinite(sa.mean) and math.isfinite(sb.mean) else math.nan
    test = welch(sa.values, sb.values)
    out: dict[str, Any] = {"key": key, "a": sa, "b": sb, "difference": diff, "test": test}
    if sa.n == 0 or sb.n == 0:
        out.update(verdict="not measured", reason="not measured")
        return out
    nd = f"not distinguishable at {_n_text(sa.n, sb.n)}"
    if test is None:
        if min(sa.n, sb.n) < 2:
            reason = "one seed: no spread to test against"
        elif sa.n_inf or sb.n_inf:
            reason = "failed meshes (inf): no test"
        else:
            reason = "no spread in either row: no test"
        out.update(verdict="not distinguishable", reason=f"{nd} ({reason})")
    elif test["p"] > ALPHA:
        out.update(verdict="not distinguishable", reason=f"{nd} (p = {test['p']:.3g})")
    else:
        better = (diff < 0) == (key in LOWER_IS_BETTER)
        out.update(verdict="better" if better else "worse", reason=f"p = {test['p']:.3g}")
    return out


def pair_comparisons(results: Mapping[str, Any], a: str, b: str) -> list[dict[str, Any]]:
    """`compare` of rows a and b on every table key that either measured."""
    ra, rb = results["methods"][a], results["methods"][b]
    out = []
    for key in TABLE_KEYS:
        c = compare(key, row_values(ra, key), row_values(rb, key))
        if c["verdict"] != "not measured":
            out.append(c)
    return out


def reference_row(results: Mapping[str, Any]) -> str | None:
    """The row the others are compared with: SoftNeRF when it ran, else the last row; None for one row."""
    methods = list(results["methods"])
    if len(methods) < 2:
        return None
    return REFERENCE_ROW if REFERENCE_ROW in methods else methods[-1]


def _seed_list(row: Mapping[str, Any]) -> list[int]:
    return [int(s) for s in row.get("seeds", [])]


# ---------------------------------------------------------------- tables
def table2_rows(results: Mapping[str, Any]) -> list[list[str]]:
    """Our rows (in the order of `results["methods"]`, mean ± std over the seeds), then the paper's."""
    rows = []
    for method, row in results["methods"].items():
        cells = [format_stats(seed_stats(row_values(row, k)), d) for k, _, d in TABLE_COLUMNS]
        rows.append([label(method), "ours", str(len(_seed_list(row)))] + cells)
    for method, paper in PAPER_TABLE2.items():
        rows.append(
            [label(method), "paper", "–"] + [format_value(paper.get(k), d) for k, _, d in TABLE_COLUMNS]
        )
    return rows


def per_seed_rows(results: Mapping[str, Any]) -> list[list[str]]:
    """One line per row and seed: the values the table's means are made of."""
    rows = []
    for method, row in results["methods"].items():
        for i, s in enumerate(_seed_list(row)):
            cells = []
            for key, _, d in TABLE_COLUMNS:
                values = row_values(row, key)
                cells.append(format_value(values[i] if i < len(values) else None, d))
            rows.append([label(method), str(s)] + cells)
    return rows


def _seconds(s: float | None) -> str:
    if s is None:
        return "–"
    s = float(s)
    return f"{s:.0f} s ({s / 60:.1f} min)" if s >= 60 else f"{s:.1f} s"


def _timing_rows(results: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for method, row in results["methods"].items():
        for seed, r in row.get("runs", {}).items():
            iters = int(r.get("iterations", 0))
            train = r.get("train_seconds")
            per_iter = f"{1000 * float(train) / iters:.0f}" if train is not None and iters else "–"
            rows.append(
                [
                    label(method),
                    str(seed),
                    str(iters),
                    _seconds(train),
                    _seconds(r.get("step_seconds")),
                    per_iter,
                    _seconds(r.get("setup_seconds")),
                    _seconds(r.get("curve_eval_seconds")),
                    _seconds(r.get("final_eval_seconds")),
                ]
            )
    return rows


def _first_reaching(curve: list[Mapping[str, Any]], key: str, level: float) -> Mapping[str, Any] | None:
    for point in curve:
        v = point.get(key)
        if v is not None and math.isfinite(float(v)) and float(v) >= level:
            return point
    return None


# ---------------------------------------------------------------- what the numbers say
def _join(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def comparisons(results: Mapping[str, Any]) -> list[str]:
    """Sentences made from the numbers: for SoftNeRF against every other row, the metrics on which it is
    better or worse at p <= ALPHA and those on which the rows are not distinguishable at this n; then
    SoftNeRF's means against the paper's numbers."""
    methods = results["methods"]
    ref = reference_row(results)
    out = []
    for other in [m for m in methods if ref is not None and m != ref]:
        comps = pair_comparisons(results, ref, other)
        na, nb = len(_seed_list(methods[ref])), len(_seed_list(methods[other]))
        head = f"- {label(ref)} vs {label(other)} ({_n_text(na, nb)} seeds): "
        if min(na, nb) < 2:
            single = "; ".join(
                f"{SHORT_NAMES[c['key']]} {format_stats(c['a'])} vs {format_stats(c['b'])}" for c in comps
            )
            out.append(
                head + f"not distinguishable at {_n_text(na, nb)} on every metric: one seed gives no spread "
                f"to test a difference against (run --seeds 2 or more). Single-run values, for reference "
                f"only: {single}."
            )
            continue
        parts = []
        for verdict in ("better", "worse"):
            hits = [c for c in comps if c["verdict"] == verdict]
            if hits:
                names = [f"{SHORT_NAMES[c['key']]} (p = {c['test']['p']:.3g})" for c in hits]
                parts.append(f"{label(ref)} is {verdict} on {_join(names)}")
        rest = [SHORT_NAMES[c["key"]] for c in comps if c["verdict"] == "not distinguishable"]
        if rest:
            parts.append(f"not distinguishable at {_n_text(na, nb)} on {_join(rest)}")
        if not parts:
            parts.append("no metric measured by both")
        summary = "; ".join(parts)
        if all(c["verdict"] == "not distinguishable" for c in comps) and comps:
            summary = f"no difference is supported: {summary}"
        out.append(head + summary + f" (Welch's t-test over the seeds, two-sided, p <= {ALPHA}).")
    if REFERENCE_ROW in methods:
        row = methods[REFERENCE_ROW]
        goal = PAPER_TABLE2[REFERENCE_ROW]
        parts = []
        for key in ("accuracy_cm", "completeness_cm", "completion_ratio_2cm"):
            s = seed_stats(row_values(row, key))
            better = (s.mean <= goal[key]) == (key in LOWER_IS_BETTER) or s.mean == goal[key]
            met = s.n > 0 and not math.isnan(s.mean) and better
            gap = f", mean difference {s.mean - goal[key]:+.3f}" if math.isfinite(s.mean) else ""
            spread = f", seeds {s.low:.3f} to {s.high:.3f}" if s.n >= 2 and math.isfinite(s.high) else ""
            verdict = "met by the mean" if met else "not met by the mean"
            parts.append(f"{SHORT_NAMES[key]} {format_stats(s)} vs {goal[key]:.3f} ({verdict}{gap}{spread})")
        out.append(
            "- Goal (SoftNeRF at least the paper's SoftNeRF numbers; its trunk, not ours): "
            + "; ".join(parts)
            + "."
        )
    return out


def significance_section(results: Mapping[str, Any]) -> list[str]:
    """The per-metric tests behind `comparisons`: one table per pair (SoftNeRF against another row)."""
    ref = reference_row(results)
    if ref is None:
        return []
    methods = results["methods"]
    lines = []
    n_tests = 0
    for other in [m for m in methods if m != ref]:
        comps = pair_comparisons(results, ref, other)
        n_tests = max(n_tests, len(comps))
        rows = []
        for c in comps:
            d = next(dec for k, _, dec in TABLE_COLUMNS if k == c["key"])
            test = c["test"]
            rows.append(
                [
                    SHORT_NAMES[c["key"]],
                    format_stats(c["a"], d),
                    format_stats(c["b"], d),
                    format_value(c["difference"], d),
                    "–" if test is None else f"{test['t']:.2f}",
                    "–" if test is None or math.isnan(test["df"]) else f"{test['df']:.1f}",
                    "–" if test is None else f"{test['p']:.3g}",
                    c["verdict"] if c["verdict"] != "not distinguishable" else c["reason"],
                ]
            )
        lines += [
            f"### {label(ref)} vs {label(other)}",
            "",
            markdown_table(
                ["Metric", label(ref), label(other), "difference", "t", "df", "p", f"verdict ({label(ref)})"],
                rows,
            ),
            "",
        ]
    if n_tests:
        lines += [
            f"Each metric is tested on its own, without a correction for multiple comparisons: with "
            f"{n_tests} metrics per pair and nothing truly different, about {n_tests * ALPHA:.1f} of them "
            f"would still come out at p <= {ALPHA} by chance. The metrics are not independent either "
            "(Chamfer-L1 is the mean of Acc. and Comp.)."
            + (
                " SoftNeRF and w/o error-guide of one seed are the same run until coarse_iters, so their "
                "seeds are paired; Welch's test ignores the pairing, which makes it the more cautious one."
                if {"softnerf", "softnerf_no_error_guide"} <= set(methods)
                else ""
            ),
            "",
        ]
    return lines


# ---------------------------------------------------------------- the code version
def code_line(machine: Mapping[str, Any]) -> str:
    """The report's statement of the code: its commit, and plainly whether the tree had uncommitted
    changes (`softnerf.eval.report.git_state`); never "clean" for a tree that was not."""
    code = machine.get("code")
    if code is None:  # results without a git_state: only the version string, if any
        version = machine.get("code_version")
        if not version:
            return "- Code: unknown version (not a git checkout, or git unavailable)."
        dirty = DIRTY_SUFFIX in version or "with local changes" in version
        commit = version.replace(DIRTY_SUFFIX, "").replace(" with local changes", "").strip()
        if not dirty:  # recorded by the earlier check, which did not look at untracked files
            return (
                f"- Code: commit {commit}; no uncommitted changes to tracked files (untracked files were "
                "not checked when these results were made)."
            )
        code = {"commit": commit, "dirty": True, "changes": []}
    commit = code["commit"]
    if code.get("dirty", True):
        changes = code.get("changes") or []
        listed = f" ({'; '.join(f'`{c.strip()}`' for c in changes)})" if changes else ""
        return (
            f"- Code: made from a tree with uncommitted changes: {commit}{DIRTY_SUFFIX}{listed}. These "
            f"numbers are not those of commit {commit} alone; rerun from a committed tree to cite them."
        )
    return f"- Code: commit {commit}, clean tree (no uncommitted changes, no untracked files)."


# ---------------------------------------------------------------- Fig. 4
def _series(
    curve: Sequence[Mapping[str, Any]], x_key: str, y_key: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x, y, band low, band high of one (mean) curve; a missing or non-finite value -> NaN (a gap)."""

    def num(v: Any) -> float:
        return float(v) if v is not None and math.isfinite(float(v)) else math.nan

    x = np.array([float(p[x_key]) for p in curve])
    y = np.array([num(p.get(y_key)) for p in curve])
    low = np.array([num(p.get(f"{y_key}_min", p.get(y_key))) for p in curve])
    high = np.array([num(p.get(f"{y_key}_max", p.get(y_key))) for p in curve])
    return x, y, low, high


def plot_fig4(
    curves: Mapping[str, Sequence[Mapping[str, Any]]],
    path: Path,
    labels: Mapping[str, str] | None = None,
    title: str = "",
    colors: Mapping[str, str] | None = None,
) -> None:
    """Fig. 4 with bands: completion ratio (2 cm, %) and Chamfer-L1 (cm) against iterations and training
    seconds. `curves`: row -> mean points ("iter", "seconds", the metric and, over several seeds, the
    metric's "_min" and "_max": the band, `BAND`); a missing value is a gap."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex="col")
    panels = [
        ("iter", "completion_ratio_2cm", axes[0, 0]),
        ("seconds", "completion_ratio_2cm", axes[0, 1]),
        ("iter", "chamfer_l1_cm", axes[1, 0]),
        ("seconds", "chamfer_l1_cm", axes[1, 1]),
    ]
    log_scale = False
    for x_key, y_key, ax in panels:
        for method, curve in curves.items():
            if not curve:
                continue
            x, y, low, high = _series(curve, x_key, y_key)
            color = (colors or {}).get(method)
            name = (labels or {}).get(method, method)
            n = max(int(p.get("n", 1)) for p in curve)
            line = ax.plot(x, y, marker="o", markersize=3, color=color, label=f"{name} (n={n})")[0]
            if n > 1:
                ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
            if y_key == "chamfer_l1_cm" and np.any(np.nan_to_num(low, nan=0.0) > 0):
                log_scale = True
        ax.grid(alpha=0.3)
    if log_scale:
        for ax in axes[1]:
            ax.set_yscale("log")
    axes[0, 0].set_ylabel("completion ratio, 2 cm gt→pred (%)")
    axes[1, 0].set_ylabel("Chamfer-L1 (cm)")
    axes[1, 0].set_xlabel("training iterations")
    axes[1, 1].set_xlabel("training wall-clock (s, evaluations excluded; mean over seeds)")
    axes[0, 0].legend(loc="lower right")
    fig.suptitle(
        (title or "Convergence on the curve configurations (Fig. 4)") + f"\nline: mean; band: {BAND}"
    )
    save_figure(fig, path)


# ---------------------------------------------------------------- report.md
def _views_text(budget: Mapping[str, Any]) -> str:
    if budget.get("final_views") is None:
        return "every view of the test configurations."
    if budget["final_views"] == 0:
        return "not measured (budget views 0)."
    return f"{budget['final_views']} view(s) per test configuration."


def _row_note(method: str, budget: Mapping[str, Any]) -> str:
    """ROW_NOTES[method], with the faithful TRBST row's rays per step and plateau schedule where the
    budget changes them (`Budget.trbst_rays`, `trbst_patience`, `trbst_validate_every`)."""
    rays = budget.get("trbst_rays")
    patience, every = budget.get("trbst_patience"), budget.get("trbst_validate_every")
    rays_text = f" (here {rays} rays per step, `--trbst-rays`)" if rays else ""
    patience_text = ""
    if patience is not None or every is not None:
        released = FAITHFUL_TRAIN["train.plateau_patience"], FAITHFUL_TRAIN["train.validate_every"]
        here = f"{released[0] if patience is None else patience} x {released[1] if every is None else every}"
        patience_text = (
            f", the plateau patience of {released[0]} validations {released[1]} steps apart (here {here}, "
            "`--trbst-patience`, `--trbst-validate-every`)"
        )
    return ROW_NOTES.get(method, "").replace("{rays}", rays_text).replace("{patience}", patience_text)


def render_report(results: Mapping[str, Any]) -> str:
    """The Markdown text of report.md from a reproduction's results (see `reproduce`)."""
    budget = results["budget"]
    ds = results["dataset"]
    machine = results["machine"]
    figures = results.get("figures", {})
    seeds = [int(s) for s in budget.get("seeds", [budget.get("seed", 0)])]
    n = len(seeds)
    seed_text = f"seed {seeds[0]}" if n == 1 else f"seeds {', '.join(map(str, seeds))} (n={n})"
    lines = [
        "# Table II / Fig. 4 reproduction: shape prediction on unseen cable lengths",
        "",
        f"- Command: `{results['command']}`",
        code_line(machine),
        f"- Started {results['started']}, finished {results['finished']}; total time "
        f"{_seconds(results['total_seconds'])} (training, evaluations and figures"
        + (", summed over resumed sessions" if results.get("resumed") else "")
        + ").",
        f"- Machine: {machine['cpu']}, {machine['cores']} cores, torch {machine['torch']} "
        f"({machine['torch_threads']} threads), device {machine['device']}"
        + (f" ({machine['gpu']})" if machine.get("gpu") else "")
        + (f", load average at the start {machine['load_average']}" if machine.get("load_average") else "")
        + f"; Python {machine['python']}, {machine['platform']}.",
        f"- Dataset: `{ds['path']}`: {ds['train_configs']} training configurations "
        f"({ds['train_images']} images), {ds['test_configs']} test configurations, "
        f"{ds['views']} views of {ds['width']} x {ds['height']} px.",
        f"- Budget `{budget['name']}`: preset `{budget['preset']}`, {budget['iters']} iterations for every "
        f"method, the same dataset, {seed_text} for every row (`train.seed`: the initialisation and the "
        "ray sampling); schedule "
        + (
            "scaled from the preset's to these iterations"
            if budget.get("scaled_schedule")
            else "the preset's"
        )
        + "".join(f", {k} {v}" for k, v in budget.get("schedule", {}).items())
        + " (SoftNeRF and its ablation are the same run until coarse_iters: error-guided sampling starts "
        "there).",
        "",
        "## Table II (test split)",
        "",
        "Accuracy: mean distance from predicted-surface points to the nearest ground-truth point; "
        "Completeness: mean distance from ground-truth points to the nearest predicted point; "
        "Ratio 2 cm gt→pred: share of ground-truth points within 2 cm of the prediction (the paper's "
        "completion ratio); pred→gt: share of predicted points within 2 cm of the ground truth (surface "
        f"that is not there lowers it) ({budget['final_points']} surface samples per mesh, marching cubes "
        f"at {budget['final_resolution']}^3 in the scene box). Chamfer-L1 = (Acc + Comp) / 2; F-scores at "
        "1, 2 and 5 mm (our trunk is 19.5 cm long, so 2 cm is lenient); tip error: distance between the "
        "predicted and the true tip, median and worst over the test configurations "
        "(`docs/results/metrics.md`). Mask MSE and IoU: " + _views_text(budget),
        "",
        (
            f"Our rows: mean ± sample standard deviation (ddof 1) over the n={n} seeds of the column `n`."
            if n > 1
            else "Our rows: one seed each (n=1), so no spread: no difference between them can be claimed."
        )
        + " The paper's rows are its Table II (its own simulated trunk, 100k iterations on a GPU), for "
        "reference only: a different robot and dataset.",
        "",
        markdown_table(["Method", "Source", "n"] + [h for _, h, _ in TABLE_COLUMNS], table2_rows(results)),
        "",
        "Per seed, means over the test configurations; a configuration whose predicted mesh is empty counts "
        "0 % in the ratios and F-scores and is left out of the distance means (see the failed counts "
        "below); its tip error is inf, so the worst tip error is inf. A row's cell is inf when a seed's "
        "value is.",
        "",
    ]
    if n > 1:
        lines += [
            "Per seed:",
            "",
            markdown_table(["Method", "seed"] + [h for _, h, _ in TABLE_COLUMNS], per_seed_rows(results)),
            "",
        ]
    failed = {
        (m, s): r.get("failed_configs", [])
        for m, row in results["methods"].items()
        for s, r in row["runs"].items()
    }
    if any(failed.values()):
        lines += [
            "Failed (empty) predictions: "
            + "; ".join(
                f"{label(m)}" + (f" seed {s}" if n > 1 else "") + f": {len(f)} of {ds['test_configs']}"
                for (m, s), f in failed.items()
            )
            + ".",
            "",
        ]
    for method, row in results["methods"].items():
        levels = [(s, r["occupancy_level"]) for s, r in row["runs"].items() if r.get("occupancy_level")]
        if not levels:
            continue
        curve = results.get("curve_calibration")
        name = SHORT_LABELS.get(method, label(method))
        first = levels[0][1]
        if len(levels) == 1:
            level_text = (
                f"its occupancy level set at {first['level']:.3g}, the level with the best inside-IoU "
                f"({first['iou']:.3f})"
            )
        else:
            level_text = (
                f"its occupancy level set at {', '.join(format(lv['level'], '.3g') for _, lv in levels)} "
                f"(seeds {', '.join(s for s, _ in levels)}), the levels with the best inside-IoU "
                f"({', '.join(format(lv['iou'], '.3f') for _, lv in levels)})"
            )
        if "frames" in first:  # from the training masks (TRBST's level_from="masks")
            lines += [
                f"{name}'s shape is {level_text.replace('inside-IoU', 'silhouette IoU')} on "
                f"{len(first['frames'])} training views' masks, no 3D mesh (`calibrate_level_on_masks`; its "
                "Fig. 4 points use the released level 0.1). " + _row_note(method, budget),
                "",
            ]
            continue
        lines += [
            f"{name}'s shape is {level_text} on {len(first['configs'])} training configurations' meshes "
            "(`SelfModel.calibrate_surface`"
            + (
                f"; the Fig. 4 points calibrate it the same way on {curve['configs']} of them"
                if curve
                else ""
            )
            + "). "
            + _row_note(method, budget),
            "",
        ]
    lines += [
        "## What the numbers say",
        "",
        f"Generated from the per-seed values above: a difference is called better or worse only where "
        f"Welch's t-test over the seeds gives p <= {ALPHA}; otherwise the rows are not distinguishable at "
        "this n, whatever their means.",
        "",
        *comparisons(results),
        "",
    ]
    sig = significance_section(results)
    if sig:
        lines += ["## Significance (per metric)", "", *sig]
    lines += [
        "## Training budget and measured times",
        "",
        "Train wall-clock: from the first to the last iteration, curve evaluations excluded (error-map "
        "refreshes, logging and checkpoints included); step time: the optimiser steps alone "
        "(`Trainer.elapsed`). Setup: loading the images and initialising the model.",
        "",
        markdown_table(
            [
                "Method",
                "seed",
                "iterations",
                "train wall-clock",
                "step time",
                "ms / iter",
                "setup",
                "curve evals",
                "final eval",
            ],
            _timing_rows(results),
        ),  # fmt: skip
        "",
    ]
    curve_cfg = results.get("curve_configs", [])
    lines += [
        "## Fig. 4: convergence",
        "",
        f"Every {budget['eval_every']} iterations (and at iteration 0) the completion ratio, Accuracy and "
        f"Completeness were measured on {len(curve_cfg)} test configuration(s) {curve_cfg} at marching-cubes "
        f"resolution {budget['curve_resolution']}^3 with {budget['curve_points']} surface samples: cheaper "
        "than the final evaluation, so the curves' last points differ a little from Table II."
        + (
            f" Lines: the mean over the {n} seeds; bands: {BAND} (a distance is a gap where any seed's mesh "
            "was empty); the seconds axis is the seeds' mean wall-clock."
            if n > 1
            else " One seed: no band."
        ),
        "",
    ]
    if figures.get("convergence"):
        lines += [f"![Fig. 4]({figures['convergence']})", ""]
    rows = []
    for method, row in results["methods"].items():
        cells = [label(method)]
        for level in (50.0, 90.0, 95.0):
            p = _first_reaching(row.get("curve", []), "completion_ratio_2cm", level)
            cells.append("never" if p is None else f"{int(p['iter'])} it / {float(p['seconds']):.0f} s")
        rows.append(cells)
    lines += [
        markdown_table(["Method", "ratio ≥ 50 %", "ratio ≥ 90 %", "ratio ≥ 95 %"], rows),
        "",
        "(first evaluation at which the curve configurations' mean completion ratio"
        + (", averaged over the seeds," if n > 1 else "")
        + " reached the level)",
        "",
    ]
    shapes = figures.get("shapes", {})
    if shapes:
        lines += [
            "## Predicted vs ground-truth shapes (Fig. 3)",
            "",
            f"Test configurations {results.get('figure_configs', [])}"
            + (f", the runs of seed {seeds[0]}" if n > 1 else "")
            + ", rendered with the dataset's ray caster from one oblique view; right: the two silhouettes "
            "overlaid.",
            "",
        ]
        for method, path in shapes.items():
            lines += [f"### {label(method)}", "", f"![{label(method)}]({path})", ""]
    lines += [
        "## Files",
        "",
        "- `results.json`: everything above; `curves.csv` (one line per row, seed and point) / "
        "`curves.json` (the mean curves): the Fig. 4 data.",
        *[
            f"- `{r['run']}`: the {label(m)} run"
            + (f" of seed {s}" if n > 1 else "")
            + f" (model.pt, log.csv, config.json); metrics: `{r['metrics_file']}`."
            for m, row in results["methods"].items()
            for s, r in row["runs"].items()
        ],
        "",
    ]
    return "\n".join(lines)


def write_report(results: Mapping[str, Any], out: Path) -> Path:
    """Write OUT/report.md (atomically) and return its path."""
    path = Path(out) / "report.md"
    atomic_write_text(path, render_report(results))
    return path


def print_summary(results: Mapping[str, Any]) -> None:
    """Print Table II (ours, mean ± std over the seeds, and the paper's rows) and the training times."""
    headers = ["method", "source", "n"] + [h.split(" ↓")[0].split(" ↑")[0] for _, h, _ in TABLE_COLUMNS]
    rows = table2_rows(results)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    print("  ".join(h.ljust(w) for h, w in zip(headers, widths)))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    for line in comparisons(results):
        print(line)
    for method, row in results["methods"].items():
        for seed, rec in row["runs"].items():
            print(
                f"{method} seed {seed}: {rec['iterations']} iterations, train {rec['train_seconds']:.0f} s, "
                f"curve evals {rec['curve_eval_seconds']:.0f} s, final eval {rec['final_eval_seconds']:.0f} s"
            )


__all__ = [
    "ALPHA",
    "BAND",
    "LOWER_IS_BETTER",
    "PAPER_TABLE2",
    "REFERENCE_ROW",
    "ROW_COLORS",
    "ROW_LABELS",
    "TABLE_COLUMNS",
    "TABLE_KEYS",
    "SeedStats",
    "code_line",
    "compare",
    "comparisons",
    "decode",
    "format_stats",
    "label",
    "pair_comparisons",
    "per_seed_rows",
    "plot_fig4",
    "print_summary",
    "render_report",
    "row_values",
    "seed_stats",
    "significance_section",
    "table2_rows",
    "table_values",
    "welch",
]
