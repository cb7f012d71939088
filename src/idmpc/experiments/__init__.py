"""Experiments of the paper, as functions the CLI and the tests call."""
