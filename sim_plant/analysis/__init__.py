"""Analysis of runs, live or offline: metrics, the run summary, the arrival judgement, the figures."""
