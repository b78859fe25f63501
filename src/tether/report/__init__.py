"""Plots and written reports."""

from tether.report.lesson import lesson_report

__all__ = ["lesson_report"]
