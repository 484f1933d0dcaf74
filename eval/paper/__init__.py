"""occdiff.eval.paper: the paper's experiments as one report (``occdiff eval paper``): the command
(``command``), the plan, the runs over worlds, the step sweep, Table I timing, the tables, figures and the
README writer, and the paper's own numbers (``reference``)."""
