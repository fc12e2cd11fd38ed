"""Layer 8 (below training and deploy): the paper's evaluation report for trained agents."""

from gridrl.report.paper import find_runs, make_report, table_ii

__all__ = ["find_runs", "make_report", "table_ii"]
