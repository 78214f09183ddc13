"""Research drivers and one-off diagnostics over the installed package, run from a
checkout (``python -m experiments.<name>``); not installed (see README.md here)."""
