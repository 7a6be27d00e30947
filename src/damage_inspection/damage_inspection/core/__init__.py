"""The report's records (part estimate, damage ranges, damage report; SI units) and the metrics
that compare a report with the truth. Every other layer builds on these."""
