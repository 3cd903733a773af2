"""Experiments as YAML: reading with ``extends`` and overrides, validation, hashing.

This layer is handed the policy an experiment is for (``resolve_experiment``); looking it up by
``policy.name`` is the policies layer's job (``n2n.policies.loading.load_experiment``)."""
from n2n.config.loader import Draft, Experiment, load_yaml_tree, read_experiment, resolve_experiment
from n2n.config.config_hash import config_hash

__all__ = ["Draft", "Experiment", "load_yaml_tree", "read_experiment", "resolve_experiment", "config_hash"]
