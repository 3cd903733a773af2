"""The runner: staged pipelines, sweeps that reuse shared stages, launchers, loggers, compare."""
