"""Evaluation: checkpoint over shards -> ADD / ADD-S / AUC tables, cardinality error, BOP CSV."""

from yolopose.evaluate.evaluator import evaluate_checkpoint, summary_line

__all__ = ["evaluate_checkpoint", "summary_line"]
