"""Fan-out logger: the same scalars to several TorchRL loggers (CSV always, W&B when enabled)."""
from __future__ import annotations

from typing import Sequence

from torchrl.record.loggers import Logger

__all__ = ["MultiLogger"]


class MultiLogger:
    """Forwards ``log_scalar`` / ``log_hparams`` / ``log_metrics`` to every logger in ``loggers``.

    TorchRL's :class:`~torchrl.trainers.Trainer` takes one logger; this lets a run write CSV and
    W&B files at once.
    """

    def __init__(self, loggers: Sequence[Logger]):
        self.loggers = list(loggers)

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        for lg in self.loggers:
            lg.log_scalar(name, float(value), step=step)

    def log_metrics(self, metrics: dict, step: int | None = None) -> None:
        for name, value in metrics.items():
            self.log_scalar(name, value, step=step)

    def log_hparams(self, cfg) -> None:
        for lg in self.loggers:
            lg.log_hparams(cfg)

    def flush(self) -> None:
        for lg in self.loggers:
            flush = getattr(lg, "flush", None)
            if callable(flush):
                flush()

    def shutdown(self) -> None:
        for lg in self.loggers:
            fn = getattr(lg, "shutdown", None) or getattr(getattr(lg, "experiment", None), "finish", None)
            if callable(fn):
                fn()
