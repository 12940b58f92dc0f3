"""Training scalars to ``workdir/metrics.jsonl`` and TensorBoard (``workdir/tensorboard``).

``metrics.jsonl`` holds one JSON object per logged step: ``phase``, ``step``, ``global_step``,
``time`` (seconds since the epoch) and the scalars. Read the events with
``tensorboard --logdir WORKDIR``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from tensorboardX import SummaryWriter


class MetricLogger:
    """Scalars to TensorBoard (``workdir/tensorboard``) and ``workdir/metrics.jsonl``.

    On resume, lines and events after the resumed step are dropped (they will be re-logged).
    Only an ``enabled`` logger (process 0) writes.

    Args:
      workdir: the run's folder.
      resume_global_step: the global step the run resumes from (0 for a fresh run).
      enabled: False makes every call a no-op (the other processes of a multi-host run).
    """

    def __init__(self, workdir: Path, resume_global_step: int, enabled: bool = True):
        self.enabled = enabled
        self.path = workdir / "metrics.jsonl"
        self.writer = None
        if not enabled:
            return
        if self.path.exists():
            keep = []
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue   # a line cut by a kill
                if rec.get("global_step", 0) <= resume_global_step:
                    keep.append(line)
            self.path.write_text("".join(k + "\n" for k in keep))
        self.writer = SummaryWriter(str(workdir / "tensorboard"),
                                    purge_step=resume_global_step + 1 if resume_global_step else None)

    def write(self, phase: str, step: int, global_step: int, scalars: dict[str, float]) -> None:
        """One line of ``metrics.jsonl`` and one TensorBoard event per scalar (tag
        ``<phase>/<name>``, at ``global_step``)."""
        if not self.enabled:
            return
        rec = {"phase": phase, "step": int(step), "global_step": int(global_step),
               "time": time.time()}
        rec.update({k: float(v) for k, v in scalars.items()})
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        for k, v in scalars.items():
            self.writer.add_scalar(f"{phase}/{k}", float(v), global_step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
