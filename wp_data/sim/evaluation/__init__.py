"""Closed-loop evaluation: policies, the evaluator, the WAM's held-out error."""
