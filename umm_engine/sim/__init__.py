"""Closed-loop simulation: the paper's scenarios, the compiled simulator, the stepping plant, the run record
(the CSV schema) and the run metrics."""
