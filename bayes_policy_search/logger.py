"""TensorBoard logging under fixed tag namespaces (rollout/, eval/, model/, cmaes/, time/)."""

from __future__ import annotations

import os

from torch.utils.tensorboard import SummaryWriter


class Logger:
    """A thin TensorBoard writer. ``log_dir`` receives the event files."""

    def __init__(self, log_dir: str | os.PathLike, *, purge_step: int | None = None) -> None:
        self.log_dir = os.fspath(log_dir)
        self.writer = SummaryWriter(self.log_dir, purge_step=purge_step)

    def scalar(self, tag: str, value: float, step: int) -> None:
        self.writer.add_scalar(tag, float(value), int(step))

    def text(self, tag: str, text: str) -> None:
        self.writer.add_text(tag, "```\n" + text + "\n```", 0)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
