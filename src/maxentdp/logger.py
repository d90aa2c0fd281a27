"""Metrics to ``metrics.csv`` (one header, every step once) and TensorBoard."""

from __future__ import annotations

import csv
import math
import os
import warnings
from pathlib import Path

from . import rundir
from .errors import RunDirError
from .metric_names import RETIRED_COLUMNS


class MetricsLogger:
    """Appends rows with a fixed set of columns; on resume, drops rows after the checkpoint."""

    def __init__(self, run_dir: Path, columns: list[str], resume_step: int | None = None, tensorboard: bool = True):
        self.path = Path(run_dir) / rundir.METRICS_FILE
        self.columns = ["step", *columns]
        if resume_step is not None and self.path.exists():
            self._truncate(resume_step)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._f = open(self.path, "a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=self.columns, extrasaction="raise")
        if new:
            self._w.writeheader()
            self._f.flush()
        self.tb = None
        self.mirror = None  # e.g. tracking.WandbRun: gets every row (log) and video (video) too
        if tensorboard:
            from tensorboardX import SummaryWriter

            kw = {"purge_step": resume_step + 1} if resume_step is not None else {}
            self.tb = SummaryWriter(logdir=str(Path(run_dir) / rundir.TENSORBOARD_DIR), flush_secs=30, **kw)

    def _truncate(self, step: int) -> None:
        """Keep the header and complete rows with step <= ``step`` (drops torn lines), atomically.

        A header other than this run's columns (torn by a crash or a cut, or of another version) is never
        appended to: the file is rebuilt under this run's header, each kept row's cells moved to their
        columns by name, and a warning says so. A file whose columns this run does not write (and cannot
        rebuild without losing them) is refused (:class:`~maxentdp.errors.RunDirError`)."""
        with open(self.path, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            return
        header, keep = rows[0], []
        for r in rows[1:]:
            if len(r) == len(header):
                try:
                    if int(r[0]) <= step:
                        keep.append(r)
                except ValueError:
                    pass
        if header != self.columns:
            foreign = [c for c in header if c not in self.columns and c not in RETIRED_COLUMNS]
            if foreign and keep:
                raise RunDirError(
                    f"{self.path}'s header names columns this run does not write ({', '.join(foreign[:3])}), so "
                    "rows appended under it would be misread. Move the file aside (the resumed run then "
                    "starts a new metrics.csv at the checkpoint's step), or restore the file the run wrote."
                )
            at = {c: i for i, c in enumerate(header)}
            keep = [[r[at[c]] if c in at else "" for c in self.columns] for r in keep]
            warnings.warn(
                f"{self.path}'s header did not match this run's columns ({len(header)} fields where the run "
                f"writes {len(self.columns)}: torn by a crash or a cut, or written by another version); the file "
                f"was rebuilt under the run's header with its {len(keep)} complete rows up to step {step}"
                + (", and the rows of the steps before are lost" if not keep and step > 0 else "")
                + ".",
                stacklevel=3,
            )
            header = self.columns
        tmp = self.path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(keep)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def log(self, step: int, values: dict) -> None:
        row = {"step": int(step)}
        for k, v in values.items():
            row[k] = repr(float(v))
        self._w.writerow(row)
        self._f.flush()
        if self.tb is not None:
            for k, v in values.items():
                if math.isfinite(float(v)):
                    self.tb.add_scalar(k, float(v), int(step))
        if self.mirror is not None:
            self.mirror.log(int(step), {k: float(v) for k, v in values.items()})

    def video(self, step: int, path: Path) -> None:
        """A video recorded at ``step`` (already on disk): passed on to the mirror."""
        if self.mirror is not None:
            self.mirror.video(int(step), Path(path))

    def scalar_tb_only(self, step: int, name: str, value: float) -> None:
        """Wall-clock quantities go to TensorBoard only, so that metrics.csv is reproducible."""
        if self.tb is not None:
            self.tb.add_scalar(name, float(value), int(step))

    def close(self) -> None:
        self._f.close()
        if self.tb is not None:
            self.tb.close()
        if self.mirror is not None:
            self.mirror.close()
            self.mirror = None
