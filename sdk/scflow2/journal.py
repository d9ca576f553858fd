"""refine-bop's output while it runs: the BOP CSV and its report grow by one image at a time (each
flushed, so an interrupted run leaves files that parse), and a progress file beside them,
OUT.done.jsonl, records every finished image so that a re-run with the same output skips it.

Format of OUT.done.jsonl: a first line {"settings": {...}} (model folder, RefinerConfig,
iterations: what the poses depend on), then one line per finished image: {"scene_id", "im_id",
"digest" (of the image's input rows), "csv": [BOP fields per row], "report": [RowReport fields per
row]}. An image is done when its line is there and its input rows are unchanged; a torn last line
is ignored (that image is refined again).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from .bop import CSV_HEADER, BopEstimate, format_results_row, parse_results_row
from .errors import InputError

if TYPE_CHECKING:
    from .refine_bop import ImageOutcome, ImageWork, RowReport


def journal_path(out_csv: Path) -> Path:
    """out_csv: the refined BOP CSV -> its progress file, OUT.done.jsonl."""
    return out_csv.with_name(out_csv.stem + ".done.jsonl")


def rows_digest(estimates: Sequence[BopEstimate]) -> str:
    """estimates: one image's input rows -> a digest of their CSV text (same rows, same digest)."""
    h = hashlib.sha1()
    for e in estimates:
        h.update(",".join(format_results_row(e)).encode() + b"\n")
    return h.hexdigest()


def _csv_writer(path: Path, header: Sequence[str], rows: list[list[str]], mode: str):
    f = path.open(mode, newline="")
    writer = csv.writer(f, lineterminator="\n")
    if mode == "w":
        writer.writerow(header)
        writer.writerows(rows)
        f.flush()
    return f, writer


class RunJournal:
    """The progress file and the two growing CSVs of one refine-bop output.

    out_csv: the refined BOP CSV; report_csv: its report; settings: what the poses depend on (a
    JSON-able dict); resume: False discards an earlier run's progress."""

    def __init__(self, out_csv: Path, report_csv: Path, settings: dict, resume: bool = True) -> None:
        self.out_csv, self.report_csv, self.path = Path(out_csv), Path(report_csv), journal_path(Path(out_csv))
        self.settings = json.loads(json.dumps(settings))
        self.done: dict[tuple[int, int], dict] = self._load() if resume and self.path.is_file() else {}
        self._files: list = []

    def _load(self) -> dict[tuple[int, int], dict]:
        lines = self.path.read_text().splitlines()
        try:
            head = json.loads(lines[0])["settings"] if lines else None
        except (json.JSONDecodeError, KeyError, TypeError):
            head = None
        if head != self.settings:
            raise InputError(f"{self.path} records a run with other settings ({head}, now {self.settings}); "
                             "pass --no-resume to refine every image again, or another --out.")
        done = {}
        for line in lines[1:]:
            try:
                e = json.loads(line)
                done[(int(e["scene_id"]), int(e["im_id"]))] = e
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                continue  # a line torn by an interruption: that image is refined again
        return done

    def finished(self, work: ImageWork) -> ImageOutcome | None:
        """work: one image's rows -> its recorded outcome when done with the same input rows, else None."""
        from .refine_bop import ImageOutcome, RowReport

        e = self.done.get((work.scene_id, work.im_id))
        if e is None or e.get("digest") != rows_digest(work.estimates) or len(e["csv"]) != len(work.rows):
            return None
        where = f"{self.path} image {work.scene_id}/{work.im_id}"
        refined = tuple(parse_results_row(r, where) for r in e["csv"])
        return ImageOutcome(work.scene_id, work.im_id, work.rows, refined, tuple(RowReport(**r) for r in e["report"]),
                            digest=e["digest"])

    def open(self, outcomes: Sequence[ImageOutcome]) -> None:
        """Start the files: the header, the outcomes already done (input order), then appends."""
        self.out_csv.parent.mkdir(parents=True, exist_ok=True)
        done = [o for o in outcomes if o.error is None]
        self._write_journal([self._entry(o) for o in done], "w")
        self.rewrite(outcomes)
        self._files = [self.path.open("a"), *(_csv_writer(p, h, [], "a")[0] for p, h in self._targets())]

    def _targets(self):
        from .refine_bop import REPORT_HEADER

        return ((self.out_csv, CSV_HEADER), (self.report_csv, REPORT_HEADER))

    def _entry(self, o: ImageOutcome) -> dict:
        return {"scene_id": o.scene_id, "im_id": o.im_id, "digest": o.digest,
                "csv": [format_results_row(e) for e in o.refined], "report": [asdict(r) for r in o.reports]}

    def _write_journal(self, entries: list[dict], mode: str) -> None:
        with self.path.open(mode) as f:
            f.write(json.dumps({"settings": self.settings}) + "\n")
            f.writelines(json.dumps(e) + "\n" for e in entries)

    def add(self, o: ImageOutcome) -> None:
        """One finished image: its rows appended to both CSVs, then (unless it failed) its progress line."""
        from .refine_bop import report_row

        j, f_csv, f_rep = self._files
        csv.writer(f_csv, lineterminator="\n").writerows(format_results_row(e) for e in o.refined)
        csv.writer(f_rep, lineterminator="\n").writerows(report_row(r) for r in o.reports)
        f_csv.flush()
        f_rep.flush()
        if o.error is None:  # a failed image is tried again by the next run
            j.write(json.dumps(self._entry(o)) + "\n")
            j.flush()

    def rewrite(self, outcomes: Sequence[ImageOutcome]) -> None:
        """Both CSVs rewritten from `outcomes`, rows in input order (replacing the files whole)."""
        from .refine_bop import report_row

        pairs = sorted(((k, e, r) for o in outcomes for k, e, r in zip(o.rows, o.refined, o.reports)), key=lambda x: x[0])
        for (path, header), rows in zip(self._targets(), ([format_results_row(e) for _, e, _ in pairs],
                                                          [report_row(r) for _, _, r in pairs])):
            tmp = path.with_name(path.name + ".tmp")
            f, _ = _csv_writer(tmp, header, rows, "w")
            f.close()
            os.replace(tmp, path)

    def close(self) -> None:
        for f in self._files:
            f.close()
        self._files = []
