"""Names and small computations shared by training, evaluation and the apps."""
from __future__ import annotations


def headline_metric(role: str) -> str:
    """The held-out figure that sums up a trained network: accuracy for the classifier, MSE for a servant."""
    return "test_accuracy" if role == "classifier" else "test_mse"
