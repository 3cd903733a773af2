"""Datasets: the embedded simulator and generator (`sim`, `synth`), GNM-format I/O and loaders.

Kept import-free on purpose: `import n2n.data` must not pull numpy, torch or PIL.
"""
