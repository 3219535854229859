"""The studies of issue 13 (the paper's experiments and three beyond it), run from the repository
root as ``python -m eval.studies.NAME``. :mod:`eval.studies.data` records and prepares the data
they read (its layout is in that module's docstring and in ``DIR/manifest.json``).
"""
