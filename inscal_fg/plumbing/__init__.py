"""What every layer may use: the error types, atomic writers and the run's transaction, a command's
exit codes, the allocation guard."""
