"""Data in: the GNM on-disk format (`gnm`, with the restricted unpickler `safe_pickle` and the
writers' shared rules `writer`), robot bags to that format (`bags`), the dataset check (`check`)
and their commands (`n2n data check`, `n2n data convert-bags`).

Kept import-free on purpose: `import n2n.ingest` must not pull numpy, torch or PIL.
"""
