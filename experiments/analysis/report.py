r"""CSVs, figures and REPORT.md of the two sweeps (paper section 3: Tables 2-4, Figures 12-18).

Each sweep binary hands its result rows (format: `experiments.analysis.sweep_rows`) to
`write_occlusion_report(rows, outdir, context)` or `write_dataset_size_report(rows, outdir,
context)`. They write CSVs into `outdir`, PNGs into `outdir/figures/`, their markdown section into
`outdir/sections/<name>.md`, and then rebuild `outdir/REPORT.md` from every section present, so one
sweep (re)writing its section never erases the other's.
"""

from __future__ import annotations

import csv
import io
import json
import math
import pathlib
import re
from collections.abc import Mapping, Sequence

import numpy as np

from experiments.analysis.sweep_rows import (
    KINDS,
    SOURCES,
    DatasetSizeRow,
    OcclusionRow,
    bins_average,
    dataset_size_table,
    group_by,
    occlusion_statistics,
    occlusion_table,
    pct,
)
from gsplat_jax.io import atomic

SECTION_ORDER = ("occlusion", "dataset_size")


def _atomic_write_text(path: pathlib.Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(path, text)


def _write_csv(path: pathlib.Path, rows: Sequence[Mapping]) -> None:
    buf = io.StringIO()
    fields = list(dict.fromkeys(k for r in rows for k in r))  # union, in order of appearance
    writer = csv.DictWriter(buf, fieldnames=fields, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    _atomic_write_text(path, buf.getvalue())


def _md_table(header: Sequence[str], body: Sequence[Sequence]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def _fmt(v, digits: int = 3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _with_interval(row: Mapping, m: str, digits: int = 3) -> str:
    text = _fmt(row[m], digits)
    if f"{m}_low" in row:
        text += f" [{_fmt(row[m + '_low'], digits)}, {_fmt(row[m + '_high'], digits)}]"
    return text


def _commands_and_configs(context: Mapping) -> str:
    """Markdown of context['commands'] (list of str) and context['configs'] (name -> mapping,
    ml_collections ConfigDict or text)."""
    if "commands" not in context or "configs" not in context:
        raise ValueError("report context needs 'commands' (list of str) and 'configs' (dict)")
    text = "Commands:\n\n```\n" + "\n".join(context["commands"]) + "\n```\n\n"
    for name, config in context["configs"].items():
        if hasattr(config, "to_dict"):
            config = config.to_dict()
        if isinstance(config, Mapping):
            config = json.dumps(config, indent=2, sort_keys=True, default=str)
        text += f"Config `{name}`:\n\n```\n{config}\n```\n\n"
    return text


def write_section(outdir, name: str, markdown: str) -> pathlib.Path:
    """Writes `outdir/sections/<name>.md` and rebuilds REPORT.md; returns the REPORT.md path."""
    if not re.fullmatch(r"[a-z0-9_]+", name):
        raise ValueError(f"section name {name!r}: use lower-case letters, digits and _")
    outdir = pathlib.Path(outdir)
    _atomic_write_text(outdir / "sections" / f"{name}.md", markdown.rstrip() + "\n")
    return write_report_md(outdir)


def write_report_md(outdir) -> pathlib.Path:
    """Rebuilds `outdir/REPORT.md` from every `outdir/sections/*.md`: SECTION_ORDER first, then
    any other section alphabetically. Image links in sections are relative to `outdir`."""
    outdir = pathlib.Path(outdir)
    files = sorted((outdir / "sections").glob("*.md"))
    rank = {n: i for i, n in enumerate(SECTION_ORDER)}
    files.sort(key=lambda p: (rank.get(p.stem, len(rank)), p.stem))
    text = "# Report\n\nResults of the experiments of the paper's section 2.4, reported as in its"
    text += " section 3. Every table is also a CSV in this folder.\n\n"
    text += "\n".join(p.read_text() for p in files)
    path = outdir / "REPORT.md"
    _atomic_write_text(path, text)
    return path


RANK_DEFINITION = (
    "Rank at one test limit = 1 + the number of train limits whose neutral F1 is higher and "
    "differs significantly from this one's (Tukey's HSD, p < {alpha}); the table averages it over "
    "the test limits. This follows the paper's section 3.1: \"The rank is determined by ordering "
    "the train settings on the neutral F1 score, using Tukey's HSD test to assign the same rank "
    'if there are no significant differences between train settings."'
)
# The paper's Table 2 (test limit -> best train limits, rendered; original) and Table 3 (source
# -> train limit -> neutral F1, letters, average rank), shown beside ours where limits match.
PAPER_TABLE2 = {
    "100": ("100", "100"), "99.9": ("100", "100"), "99": ("100", "100"),
    "95": ("100, 95", "95"), "90": ("95", "95"), "85": ("95", "95"), "80": ("95", "95"),
    "75": ("95", "95"), "70": ("95", "95"), "65": ("95, 75", "85, 95"), "60": ("75", "95, 85"),
    "55": ("75, 65", "85, 95"), "50": ("75", "85"),
}  # fmt: skip
PAPER_TABLE3 = {
    "rendered": {"100": (0.969, "a", 2.53), "95": (0.970, "a", 1.54), "85": (0.954, "b", 2.46),
                 "75": (0.928, "c", 2.92), "65": (0.888, "d", 4.15), "55": (0.808, "e", 5.46)},
    "original": {"100": (0.924, "a", 2.15), "95": (0.927, "a", 1.31), "85": (0.910, "b", 2.23),
                 "75": (0.878, "c", 3.61), "65": (0.834, "d", 4.61), "55": (0.769, "e", 5.69)},
}  # fmt: skip


def _limits(group: str) -> str:
    return ", ".join(f"<={g.strip()}%" for g in re.split("[;,]", group))


def _table2_md(best_rows: Sequence[Mapping], sources: Sequence[str]) -> str:
    """Markdown Table 2: per test limit, the best group of each source, and the paper's."""
    tests = sorted({r["test_limit"] for r in best_rows}, reverse=True)
    group = {(r["source"], r["test_limit"]): r["best_group"] for r in best_rows}
    body = []
    for t in tests:
        paper = PAPER_TABLE2.get(pct(t))
        ours = [_limits(group[(s, t)]) if (s, t) in group else "" for s in sources]
        ref = [
            _limits(paper[("rendered", "original").index(s)]) if paper else "--" for s in sources
        ]
        body.append([f"<={pct(t)}%", *ours, *ref])
    header = [f"train ({s})" for s in sources] + [f"paper ({s})" for s in sources]
    return _md_table(["test occlusion", *header], body)


def _bold(text: str, on) -> str:
    return f"**{text}**" if on else text


def _table3_md(train_rows: Sequence[Mapping], sources: Sequence[str]) -> str:
    """Markdown Table 3 in the paper's layout (train limits down, sources across): our neutral F1
    with letters, average rank and best-group count, then the paper's values. Ours are bold
    where sharing a letter with the best neutral F1, and where the rank is the lowest."""
    trains = sorted({r["train_limit"] for r in train_rows}, reverse=True)
    cell = {(r["source"], r["train_limit"]): r for r in train_rows}
    top, low = {}, {}
    for s in sources:
        mine = [r for r in train_rows if r["source"] == s]
        top[s] = set(max(mine, key=lambda r: r["neutral_f1"])["letters"])
        low[s] = min(r["average_rank"] for r in mine)
    body = []
    for tr in trains:
        line = [f"<={pct(tr)}%"]
        for s in sources:
            r, paper = cell.get((s, tr)), PAPER_TABLE3[s].get(pct(tr))
            if r is None:
                line += ["", "", ""]
            else:
                line += [
                    _bold(f"{_fmt(r['neutral_f1'])}^{r['letters']}", top[s] & set(r["letters"])),
                    _bold(_fmt(r["average_rank"], 2), r["average_rank"] == low[s]),
                    f"{r['best_group_count']} of {r['num_test_limits']}",
                ]
            line.append(f"{paper[0]:.3f}^{paper[1]}, {paper[2]:.2f}" if paper else "--")
        body.append(line)
    header = ["train occlusion"]
    for s in sources:
        header += [f"{s} neutral F1", f"{s} rank", f"{s} in best group", f"paper {s} F1, rank"]
    return _md_table(header, body)


def _pivot_md(table: Sequence[Mapping], source: str, metric: str) -> str:
    """Markdown of one metric of a source: train limits down, test limits across."""
    cell = {(r["train_limit"], r["test_limit"]): r for r in table if r["source"] == source}
    trains = sorted({k[0] for k in cell}, reverse=True)
    tests = sorted({k[1] for k in cell}, reverse=True)
    body = [[f"<={pct(tr)}%", *[_fmt(cell[(tr, te)][metric]) for te in tests]] for tr in trains]
    return _md_table(["train \\ test", *[f"<={pct(t)}%" for t in tests]], body)


def _bins_md(bins: Mapping) -> str:
    e = bins["edges"]
    return _md_table(
        ["occlusion [%]", "labels", "recall", "position error [mm]", "angle error [deg]"],
        [
            [f"{100 * e[b]:.0f}-{100 * e[b + 1]:.0f}", f"{bins['num_labels'][b]:.0f}",
             _fmt(bins["recall"][b]), _fmt(bins["position_error_mm"][b], 2),
             _fmt(bins["angle_error_deg"][b], 1)]
            for b in range(len(e) - 1)
        ],
    )  # fmt: skip


def _best_model(train_rows: Sequence[Mapping], source: str) -> float:
    """Train limit with the lowest average rank (higher neutral F1 breaks ties)."""
    mine = [r for r in train_rows if r["source"] == source]
    return min(mine, key=lambda r: (r["average_rank"], -r["neutral_f1"]))["train_limit"]


def _heading(title: str, context: Mapping) -> str:
    return f"## {title}\n\n" + (f"{context['notes']}\n\n" if context.get("notes") else "")


def write_occlusion_report(rows: Sequence, outdir, context: Mapping) -> pathlib.Path:
    """Writes occlusion_sweep.csv, best_groups.csv, train_performance.csv, the figures and the
    'occlusion' section of REPORT.md; returns the REPORT.md path.

    rows: occlusion-sweep rows (`sweep_rows` docstring), dicts or OcclusionRow.
    context: 'commands' [str], 'configs' {name: config}; optional 'alpha' (0.05),
      'bins_test_limit' (test limit whose per_bin is drawn; default the largest with per_bin),
      'notes' (markdown put under the heading)."""
    from experiments.analysis import figures

    rows = [OcclusionRow.from_dict(r, f"occlusion row {i}") for i, r in enumerate(rows)]
    if not rows:
        raise ValueError("write_occlusion_report: no rows")
    outdir = pathlib.Path(outdir)
    alpha = float(context.get("alpha", 0.05))
    table = occlusion_table(rows)
    best_rows, train_rows = occlusion_statistics(rows, alpha)
    _write_csv(outdir / "occlusion_sweep.csv", table)
    _write_csv(outdir / "best_groups.csv", best_rows)
    _write_csv(outdir / "train_performance.csv", train_rows)
    sources = [s for s in SOURCES if any(r.source == s for r in rows)]

    md = _heading("Label occlusion experiment", context)
    md += "Full results: [occlusion_sweep.csv](occlusion_sweep.csv) (one row per source, train "
    md += "limit and test limit; metrics and interval bounds averaged over seeds).\n\n"
    md += "### Detection against the test occlusion limit (Figures 12-13)\n\n"
    for s in sources:
        name = f"figures/occlusion_f1_neutral_f1_vs_test_limit_{s}.png"
        figures.detection_vs_test_limit(table, s, outdir / name)
        md += f"![F1 and neutral F1 against test occlusion limit, {s} images]({name})\n\n"
        md += f"Neutral F1, {s} images:\n\n" + _pivot_md(table, s, "neutral_f1") + "\n"

    md += "### Best train limits per test limit (Table 2)\n\n"
    md += f"Train limits in the best-performing group of Tukey's HSD (p > {alpha} between them)"
    md += " on the neutral F1 of disjoint folds of the test images (each photo or view whole;"
    md += " averaged over seeds), best mean first "
    md += "([best_groups.csv](best_groups.csv)); the paper's Table 2 beside them.\n\n"
    md += _table2_md(best_rows, sources) + "\n"
    md += "### Train limits across all test limits (Table 3)\n\n"
    md += "Neutral F1 averaged over the test limits; letters: Tukey's HSD groups on the folds'"
    md += f" averages (different letters: p < {alpha}). "
    md += RANK_DEFINITION.format(alpha=alpha) + " `in best group` counts the test limits at "
    md += "which the train limit is in the best group of Table 2. The paper's Table 3 beside "
    md += "([train_performance.csv](train_performance.csv)).\n\n"
    md += _table3_md(train_rows, sources) + "\n"

    md += "### Performance per fruit occlusion of the best model (Figures 14-15)\n\n"
    for s in sources:
        best = _best_model(train_rows, s)
        with_bins = [r for r in rows if r.source == s and r.train_limit == best and r.per_bin]
        if not with_bins:
            md += f"No per-bin results for {s} images at train limit <={pct(best)}%.\n\n"
            continue
        te = float(context.get("bins_test_limit", max(r.test_limit for r in with_bins)))
        chosen = [r for r in with_bins if r.test_limit == te]
        if not chosen:
            raise ValueError(f"occlusion rows of {s}: no per_bin at bins_test_limit {te}")
        title = f"{s} train images, train <={pct(best)}%, test <={pct(te)}%"
        name = f"figures/occlusion_bins_{s}_train{pct(best)}.png"
        bins = bins_average(chosen)
        figures.occlusion_bins(bins, title, outdir / name)
        md += f"Best model ({title}; lowest average rank), {len(chosen)} seed(s):\n\n"
        md += f"![Recall, position and angle error per fruit occlusion, {title}]({name})\n\n"
        md += _bins_md(bins) + "\n"
    md += "### Commands and configs\n\n" + _commands_and_configs(context)
    return write_section(outdir, "occlusion", md)


# The paper's Table 4 (section 3.3): column -> values of the rows of COMPARISON_ROWS. RN205 and
# RN226 are the paper's citation keys (a multi-stage detector; FRESHNet). Values marked 1 were
# computed by the paper from reported precision and recall; RN205's angle error is a median.
COMPARISON_ROWS = (
    "3D annotations",
    "2D annotations",
    "Instances in dataset",
    "mAP",
    "F1",
    "Neutral F1",
    "Pitch error [deg]",
    "Yaw error [deg]",
    "Vector angle error [deg] (mean)",
    "Vector angle error [deg] (median)",
    "Euclidean distance [mm]",
)
PAPER_TABLE4 = {
    "Multi-stage [RN205]": (
        "N/A",
        "1,000",
        "1,000",
        "0.8911",
        "0.901^1",
        "--",
        "--",
        "--",
        "--",
        "17.6",
        "--",
    ),
    "FRESHNet [RN226]": (
        "9,044",
        "N/A",
        "9,044",
        "0.782",
        "0.784^1",
        "--",
        "23.88",
        "34.43",
        "--",
        "--",
        "--",
    ),
    "Paper's pipeline": (
        "105",
        "N/A",
        "28,191",
        "--",
        "0.943",
        "--",
        "25.76",
        "32.99",
        "48.1",
        "--",
        "7.13",
    ),
}


def comparison_table(row: Mapping, context: Mapping) -> str:
    """Markdown Table 4: the paper's three columns plus ours from a dataset_size.csv row and
    context['manual_annotations'] / context['labels_produced'] (n/a where absent)."""

    def count(key):
        return f"{int(context[key]):,}" if context.get(key) is not None else "n/a"

    ours = (
        count("manual_annotations"),
        "N/A",
        count("labels_produced"),
        "--",
        _fmt(row["f1"]),
        _fmt(row["neutral_f1"]),
        _fmt(row["pitch_error_deg"], 2),
        _fmt(row["yaw_error_deg"], 2),
        _fmt(row["angle_error_deg"], 1),
        _fmt(row["angle_error_median_deg"], 1),
        _fmt(row["position_error_mm"], 2),
    )
    columns = dict(PAPER_TABLE4, **{"This reproduction": ours})
    return _md_table(
        ["", *columns],
        [[name, *[c[i] for c in columns.values()]] for i, name in enumerate(COMPARISON_ROWS)],
    )


def write_dataset_size_report(rows: Sequence, outdir, context: Mapping) -> pathlib.Path:
    """Writes dataset_size.csv, the figures and the 'dataset_size' section of REPORT.md (with
    Table 4); returns the REPORT.md path.

    rows: dataset-size rows (`sweep_rows` docstring), dicts or DatasetSizeRow.
    context: 'commands' [str], 'configs' {name: config}; optional 'train_limit' and
      'test_limit' (fractions, for the text), 'reference_labels' (label count of fraction 1),
      'manual_annotations', 'labels_produced' (ints, Table 4), 'comparison_kind' (default
      'original') and 'comparison_fraction' (default its largest) selecting our Table 4 column,
      'notes' (markdown put under the heading)."""
    from experiments.analysis import figures

    rows = [DatasetSizeRow.from_dict(r, f"dataset-size row {i}") for i, r in enumerate(rows)]
    if not rows:
        raise ValueError("write_dataset_size_report: no rows")
    outdir = pathlib.Path(outdir)
    table = dataset_size_table(rows)
    _write_csv(outdir / "dataset_size.csv", table)

    md = _heading("Dataset size experiment", context)
    setting = []
    if context.get("train_limit") is not None:
        setting.append(f"trained on labels <={pct(float(context['train_limit']))}% occluded")
    if context.get("test_limit") is not None:
        setting.append(f"tested on original images <={pct(float(context['test_limit']))}%")
    if context.get("reference_labels") is not None:
        setting.append(f"label count 1 = {int(context['reference_labels']):,} labels")
    md += ("Models " + ", ".join(setting) + ".\n\n") if setting else ""
    md += "[dataset_size.csv](dataset_size.csv): one row per kind and normalised label count, "
    md += "metrics and interval bounds averaged over seeds; baselines are the angle errors of "
    md += "predicting the zero orientation and one constant axis for the same fruits.\n\n"
    md += (
        _md_table(
            [
                "kind",
                "label count",
                "train labels",
                "seeds",
                "F1",
                "neutral F1",
                "position [mm]",
                "angle [deg]",
                "zero-orientation [deg]",
                "constant axis [deg]",
            ],
            [
                [
                    r["kind"],
                    f"{r['fraction']:g}",
                    f"{r['train_labels']:.0f}",
                    r["num_seeds"],
                    _with_interval(r, "f1"),
                    _with_interval(r, "neutral_f1"),
                    _with_interval(r, "position_error_mm", 2),
                    _with_interval(r, "angle_error_deg", 1),
                    _fmt(r["zero_axis_angle_error_deg"], 1),
                    _fmt(r["constant_axis_angle_error_deg"], 1),
                ]
                for r in table
            ],
        )
        + "\n"
    )
    figures.detection_vs_label_count(table, outdir / "figures/dataset_size_f1_neutral_f1.png")
    figures.pose_vs_label_count(table, outdir / "figures/dataset_size_pose_errors.png")
    md += "### Detection against label count (Figure 16)\n\n"
    md += "![F1 and neutral F1 against normalised label count]"
    md += "(figures/dataset_size_f1_neutral_f1.png)\n\n"
    md += "### Pose errors against label count (Figure 17)\n\n"
    md += "![Position and angle error against normalised label count, with baselines]"
    md += "(figures/dataset_size_pose_errors.png)\n\n"
    md += "### Predicted orientations (Figure 18)\n\n"
    for kind in [k for k in KINDS if any(r.kind == k for r in rows)]:
        group = [r for r in rows if r.kind == kind]
        by_fraction = {
            f[0]: (
                np.concatenate([r.predicted_axes for r in g]),
                np.concatenate([r.true_axes for r in g]),
            )
            for f, g in group_by(group, "fraction").items()
        }
        name = f"figures/dataset_size_orientations_{kind}.png"
        title = f"pitch and yaw of matched test fruits, {kind} train images (all seeds)"
        figures.orientation_histograms(by_fraction, title, outdir / name)
        md += f"![Predicted and true pitch and yaw, {kind} train images]({name})\n\n"

    kind = context.get("comparison_kind", "original")
    candidates = [r for r in table if r["kind"] == kind]
    if not candidates:
        raise ValueError(f"dataset-size rows: no rows of comparison_kind {kind!r}")
    fraction = float(context.get("comparison_fraction", max(r["fraction"] for r in candidates)))
    chosen = [r for r in candidates if r["fraction"] == fraction]
    if not chosen:
        raise ValueError(f"dataset-size rows: no {kind} rows at comparison_fraction {fraction}")
    md += "### Annotation effort and performance (Table 4)\n\n"
    md += "The first three columns are the paper's Table 4 (section 3.3; ^1: computed by the "
    md += "paper from reported precision and recall; the multi-stage angle error is a median). "
    md += f"Ours: {kind} train images at label count {fraction:g}.\n\n"
    md += comparison_table(chosen[0], context) + "\n"
    md += "### Commands and configs\n\n" + _commands_and_configs(context)
    return write_section(outdir, "dataset_size", md)


def verify_report(outdir, csv_names: Sequence[str] = ()) -> dict:
    """Checks a written report: REPORT.md exists, every file it links to exists, every PNG
    under outdir is a PNG, and each CSV of `csv_names` parses with at least one row.
    Returns {csv name: row count}; raises ValueError naming the first problem."""
    outdir = pathlib.Path(outdir)
    md_path = outdir / "REPORT.md"
    if not md_path.is_file():
        raise ValueError(f"{md_path}: missing")
    for link in re.findall(r"\]\(([^)#\s]+)\)", md_path.read_text()):
        if "://" not in link and not (outdir / link).exists():
            raise ValueError(f"{md_path}: links to missing file {link}")
    for png in outdir.rglob("*.png"):
        if png.read_bytes()[:8] != b"\x89PNG\r\n\x1a\n":
            raise ValueError(f"{png}: not a PNG file")
    counts = {}
    for name in csv_names:
        path = outdir / name
        if not path.is_file():
            raise ValueError(f"{path}: missing")
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows:
            raise ValueError(f"{path}: no rows")
        counts[name] = len(rows)
    return counts
