"""Evaluation under the HeLiPR benchmark protocol: faiss retrieval, Recall@N / PR, Table I, report.

``evaluate``, ``merge_results`` and ``write_report`` load their modules on first use (nothing heavy
at import time). Details: docs/EVALUATION.md.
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


def merge_results(*args: Any, **kwargs: Any) -> EvaluationResult:
    """See `helios_lpr.evaluation.protocol.merge_results` (several places -> one result)."""
    from helios_lpr.evaluation.protocol import merge_results as _merge

    return _merge(*args, **kwargs)


__all__ = ["evaluate", "merge_results", "write_report"]
