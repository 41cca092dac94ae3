"""The outputs of a run: the table, JSON, residuals CSV, figures, the HTML report, the registry of
output writers."""
