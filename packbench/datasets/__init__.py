"""The data model of a prepared dataset.

The on-disk store (manifest, load, verify), mesh file I/O and online sequences. It imports
nothing of the build pipeline (:mod:`packbench.build`).
"""
