"""Implementations of `gondola-rt` subcommands; `gondola_rt.cli` parses and imports them lazily."""
