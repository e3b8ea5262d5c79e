"""The app around the stages: the command line, the one-command pipeline and the report."""
