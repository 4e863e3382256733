"""One-shot command-line verbs: topic, node, param, impair, info, recover, rerun, plot/report, sim/check."""
