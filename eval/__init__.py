"""occdiff.eval: the paper's experiments, metrics, figures and reports."""
