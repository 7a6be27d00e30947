"""The report's records (part estimate, damage ranges, damage report; SI units), the metrics
that compare a report with the truth, and the robust-scale constant every noise estimate uses.
Every other layer builds on these."""
