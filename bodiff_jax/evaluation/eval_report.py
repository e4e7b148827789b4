"""Evaluation results (`EvalResult`) and their files: the Table-1 columns, every metric and
the per-sequence rows as Markdown (`results_markdown`), plus metrics.json (`write_results`,
atomic)."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bodiff_jax.evaluation import metrics as metrics_lib
from bodiff_jax.evaluation.fid import FID_NAME
from bodiff_jax.io.fileio import write_json, write_text
from bodiff_jax.evaluation.metrics import TABLE1_COLUMNS

__all__ = ["ALL_COLUMNS", "SEQUENCE_COLUMNS", "EvalResult", "results_markdown", "write_results"]


@dataclasses.dataclass
class EvalResult:
    """What `evaluate_split` measured.

    per_sequence: one dict a sequence (name, frames, the METRIC_KEYS).
    overall: aggregate_metrics over sequences (+ "fid" when computed, + num_sequences).
    predictions: name -> dict(positions (T, 22, 3), pose_aa (T, 22, 3), rot6d (T, 22, 6)) when
      keep_predictions was set, else empty.
    """

    method: str
    per_sequence: list[dict[str, Any]]
    overall: dict[str, float]
    predictions: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

ALL_COLUMNS: tuple[str, ...] = TABLE1_COLUMNS + (
    "geodesic_deg", "hand_pe_cm", "upper_pe_cm", "lower_pe_cm", "root_pe_cm",
    "gt_jitter_km_s3", "num_sequences")
SEQUENCE_COLUMNS: tuple[str, ...] = ("frames", "mpjpe_cm", "mpjre_deg", "mpjve_cm_s",
                                     "jitter_km_s3", "hand_pe_cm", "geodesic_deg")


def results_markdown(results: Sequence[EvalResult], *, title: str | None = None,
                     notes: Sequence[str] = (), per_sequence: bool = True) -> str:
    """Markdown: the Table-1 columns, every metric, then each method's per-sequence rows."""
    rows = {r.method: r.overall for r in results}
    parts = []
    if title:
        parts.append(f"# {title}\n")
    parts += [*(f"{n}\n" for n in notes)]
    parts.append("## Table 1 columns\n")
    parts.append(metrics_lib.metrics_markdown(rows, TABLE1_COLUMNS))
    parts.append("## All metrics\n")
    parts.append(metrics_lib.metrics_markdown(rows, ALL_COLUMNS))
    if any("fid" in r.overall for r in results):
        parts.append(f"FID column: {FID_NAME}, a project-trained extractor; not comparable "
                     "with the paper's FID.\n")
    if per_sequence:
        for r in results:
            parts.append(f"## Per sequence: {r.method}\n")
            parts.append(_sequence_table(r.per_sequence))
    return "\n\n".join(p.strip("\n") for p in parts) + "\n"


def _sequence_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Per-sequence Markdown rows: name, frames (an integer), then SEQUENCE_COLUMNS[1:]."""
    info = metrics_lib.COLUMN_INFO
    cols = SEQUENCE_COLUMNS[1:]
    lines = ["| Sequence | frames | " + " | ".join(info[c][0] for c in cols) + " |",
             "|---|---:|" + "---:|" * len(cols)]
    for r in rows:
        cells = [str(r["name"]), str(int(r["frames"]))]
        cells += [f"{float(r[c]):.{info[c][1]}f}" for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_results(out_dir: str | os.PathLike, results: Sequence[EvalResult], *,
                  meta: Mapping[str, Any] | None = None, title: str | None = None,
                  notes: Sequence[str] = ()) -> tuple[Path, Path]:
    """Writes out_dir/metrics.json (meta, then per method overall + per sequence) and
    out_dir/metrics.md, both atomically -> their paths."""
    out = Path(out_dir)
    payload = {
        **(dict(meta) if meta else {}),
        "fid_name": FID_NAME,
        "methods": {r.method: {"overall": r.overall, "per_sequence": r.per_sequence,
                               "info": r.info} for r in results},
    }
    if len(results) == 1:  # the common single-model case, flat for easy reading
        payload["overall"] = results[0].overall
    json_path = write_json(out / "metrics.json", payload)
    md_path = write_text(out / "metrics.md", results_markdown(results, title=title, notes=notes))
    return json_path, md_path
