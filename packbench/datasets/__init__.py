"""The data model of a prepared dataset: the on-disk store (manifest, load, verify), mesh file
I/O and online sequences. It imports nothing of the build pipeline (:mod:`packbench.build`).
"""
