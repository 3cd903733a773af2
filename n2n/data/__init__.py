"""The dataset core: the `dataset` plugin over GNM-format folders, windows and goals, frame and
feature caches, the LightningDataModule and per-sample stage tables. The format itself lives in
n2n.ingest, the embedded simulator and generator in n2n.sim, narrators in n2n.narration.

Kept import-free on purpose: `import n2n.data` must not pull numpy, torch or PIL.
"""
