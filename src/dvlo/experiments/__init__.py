"""The paper's experiments on our data (issue 6): sensor degradations, the benchmark over variants and sequences,
the ablation variants and the figures. `dvlo benchmark` and `dvlo viz clusters` are the command-line entry points;
docs/experiments.md says how to reproduce each table."""
