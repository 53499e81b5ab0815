"""Predictors: plugins of the ``capo.predictors`` entry-point group."""

from capo.predictors.base import Predictor, check_futures

__all__ = ["Predictor", "check_futures"]
