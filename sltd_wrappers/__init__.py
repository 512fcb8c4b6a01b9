"""Wrappers for sequential learning-to-defer, grouped by kind."""

from sltd_wrappers.deferral import DeferralWrapper, TargetOrDeferWrapper

__all__ = ["DeferralWrapper", "TargetOrDeferWrapper"]
