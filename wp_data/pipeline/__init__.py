"""Pipelines (several stages, skipped when nothing they depend on changed) and the JSON schemas of
the YAML files users write."""
