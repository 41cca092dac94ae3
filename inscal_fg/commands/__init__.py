"""The command line: what the session commands share, compare and its joint branch, apply, plan,
history, the inscal-fg dispatcher."""
