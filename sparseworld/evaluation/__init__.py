"""sparseworld.evaluation: the paper's result tables on real scenes (``sparseworld eval``), torch-free.

Predictions in (``sparseworld.runtime.predictions.Prediction``, one per keyframe), metrics
out: future instance forecasting (``detection``, ``mapping``), motion (``motion``) and
planning (``planning``); reference predictors (``references``); the loop (``harness``) and
the outputs (``report``).
"""
from .harness import EvalConfig, evaluate
from .report import write_report

__all__ = ["EvalConfig", "evaluate", "write_report"]
