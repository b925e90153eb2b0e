"""Evaluation under the HeLiPR benchmark protocol: faiss retrieval, Recall@N / PR, Table I, report.

``evaluate`` and ``write_report`` load their modules on first use (nothing heavy at import time).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from helios_lpr.evaluation.protocol import EvaluationResult


def evaluate(*args: Any, **kwargs: Any) -> EvaluationResult:
    """See `helios_lpr.evaluation.protocol.evaluate`."""
    from helios_lpr.evaluation.protocol import evaluate as _evaluate

    return _evaluate(*args, **kwargs)


def write_report(*args: Any, **kwargs: Any) -> Any:
    """See `helios_lpr.evaluation.report.write_report`."""
    from helios_lpr.evaluation.report import write_report as _write_report

    return _write_report(*args, **kwargs)


__all__ = ["evaluate", "write_report"]
