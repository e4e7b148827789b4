"""What a `bodiff prepare` run did, per split: counts, skipped and missing files, printed
(`PrepareSummary.format`) and saved as summary.json (`to_json`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

__all__ = ["PrepareSummary", "SplitSummary"]


@dataclasses.dataclass(kw_only=True)
class SplitSummary:
    split: str
    listed: int = 0
    prepared: int = 0  # newly prepared this run
    reused: int = 0  # taken from the cache
    num_frames: int = 0
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    missing: list[str] = dataclasses.field(default_factory=list)
    consolidated: str = "none"  # "written", "up to date" or "none"

    @property
    def num_sequences(self) -> int:
        return self.prepared + self.reused


@dataclasses.dataclass(kw_only=True)
class PrepareSummary:
    out_dir: str
    amass_root: str
    splits: dict[str, SplitSummary]
    seconds: float = 0.0

    @property
    def num_sequences(self) -> int:
        return sum(s.num_sequences for s in self.splits.values())

    def format(self, max_items: int = 15) -> str:
        lines = [f"prepared {self.amass_root} -> {self.out_dir} in {self.seconds:.1f} s"]
        for s in self.splits.values():
            lines.append(
                f"  {s.split}: {s.num_sequences} sequences ({s.prepared} new, {s.reused} cached),"
                f" {s.num_frames} frames ({s.num_frames / 60.0 / 60.0:.1f} min at 60 fps);"
                f" {len(s.skipped)} skipped, {len(s.missing)} missing of {s.listed} listed;"
                f" arrays {s.consolidated}"
            )
            for rel, reason in s.skipped[:max_items]:
                lines.append(f"    skipped {rel}: {reason}")
            if len(s.skipped) > max_items:
                lines.append(f"    ... and {len(s.skipped) - max_items} more skipped")
            if s.missing:
                by_folder: dict[str, int] = {}
                for rel in s.missing:
                    top = rel.split("/", 1)[0]
                    by_folder[top] = by_folder.get(top, 0) + 1
                counts = ", ".join(f"{k} {v}" for k, v in by_folder.items())
                lines.append(f"    missing by folder: {counts}")
            for rel in s.missing[: min(max_items, 3)]:
                lines.append(f"    missing {rel}")
            if len(s.missing) > min(max_items, 3):
                lines.append(f"    ... and {len(s.missing) - min(max_items, 3)} more missing")
        lines.append(f"  full list: {Path(self.out_dir) / 'summary.json'}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)
