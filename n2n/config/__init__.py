"""Experiments as YAML: loading with ``extends`` and overrides, validation, hashing."""
from n2n.config.loader import Experiment, load_experiment, load_yaml_tree
from n2n.config.hashing import config_hash

__all__ = ["Experiment", "load_experiment", "load_yaml_tree", "config_hash"]
