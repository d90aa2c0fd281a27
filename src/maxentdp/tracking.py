"""Weights & Biases, optional (``train --wandb``, ``pip install 'maxentdp[wandb]'``).

One W&B run per run directory mirrors the resolved configuration, every row of ``metrics.csv`` under
the same names (x axis: the metric ``step``, the CSV's step column) and, with ``--video-every``, the
evaluation videos (``eval/video``). The run's files go to ``RUN_DIR/wandb/``; ``WANDB_MODE=offline``
keeps everything on the machine (``wandb sync`` uploads it later). A resumed run continues the same W&B
run (its id is kept in ``RUN_DIR/wandb.json``). Non-finite values (no episode finished yet) are left
out, as in TensorBoard.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

from .errors import ConfigError

ID_FILE = "wandb.json"
INSTALL = "pip install 'maxentdp[wandb]'"


def require_wandb():
    """The ``wandb`` module, or a :class:`ConfigError` saying how to install it."""
    try:
        import wandb
    except ImportError:
        raise ConfigError(
            f"--wandb mirrors the run to Weights & Biases, whose client is not installed here. "
            f"Install it with `{INSTALL}` (or `pip install wandb`), then log in with `wandb login` "
            "or set WANDB_MODE=offline to keep the run on this machine, and rerun. Nothing was "
            "written."
        ) from None
    return wandb


def run_name(run_dir: Path) -> str:
    """``<env>/<variant>/seed<k>`` for a sweep trial (or a --seeds member), else the directory's name."""
    run_dir = Path(run_dir).resolve()
    if re.fullmatch(r"seed\d+", run_dir.name):
        return "/".join(run_dir.parts[-3:])
    return run_dir.name


class WandbRun:
    """The mirror of one run directory (the ``mirror`` of its :class:`~maxentdp.logger.MetricsLogger`)."""

    def __init__(self, cfg, run_dir: Path, resume: bool, group: str | None = None, info: dict | None = None):
        wandb = require_wandb()
        self._wandb = wandb
        run_dir = Path(run_dir)
        id_path = run_dir / ID_FILE
        run_id = None
        if resume and id_path.is_file():
            try:
                run_id = json.loads(id_path.read_text())["id"]
            except (OSError, ValueError, KeyError, TypeError):
                run_id = None
        try:
            self.run = wandb.init(
                project=cfg.wandb_project,
                group=group,
                name=run_name(run_dir),
                dir=str(run_dir),
                config={**cfg.to_dict(), **(info or {})},
                id=run_id,
                resume="allow" if run_id else None,
                reinit="create_new",
                settings=wandb.Settings(console="off"),
            )
        except Exception as e:
            raise ConfigError(
                f"Weights & Biases could not start a run ({type(e).__name__}: {e}). Log in with "
                "`wandb login`, or set WANDB_MODE=offline to record the run on this machine and "
                f"upload it later with `wandb sync {run_dir}/wandb/offline-run-*`; or leave out "
                f"--wandb (resume with `maxentdp train --resume {run_dir} --no-wandb`)."
            ) from None
        self.run.define_metric("step")
        self.run.define_metric("*", step_metric="step")
        id_path.write_text(json.dumps({"id": self.run.id, "project": cfg.wandb_project, "group": group}, indent=1))

    def log(self, step: int, values: dict) -> None:
        """One metrics.csv row (the same names)."""
        row = {k: v for k, v in values.items() if math.isfinite(v)}
        if row:
            self.run.log({"step": int(step), **row})

    def video(self, step: int, path: Path) -> None:
        self.run.log({"step": int(step), "eval/video": self._wandb.Video(str(path), format="mp4")})

    def close(self) -> None:
        self.run.finish()
