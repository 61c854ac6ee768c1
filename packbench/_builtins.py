"""Registrations of the built-in datasets, generators and methods (string entry points: cheap)."""

from packbench.registry import datasets, generators

datasets.register("blockout-v1", "packbench.datasets.catalog:blockout_recipe", "BlockOut polycubes (SPEC §8)")
datasets.register("general-v1", "packbench.datasets.catalog:general_recipe", "daily-life objects (SPEC §8)")
datasets.register("kitchen-v1", "packbench.datasets.catalog:kitchen_recipe", "bowls, boards, fruit (SPEC §8)")
datasets.register("abc-v1", "packbench.datasets.catalog:abc_recipe", "mechanical CAD parts (SPEC §8)")

generators.register("uniform-v0", "packbench.datasets.sequences:UniformGenerator", "shape, pose, yaw uniform")
generators.register("category-v0", "packbench.datasets.sequences:CategoryGenerator", "Kitchen category emitter")
generators.register("from-file-v0", "packbench.datasets.sequences:FileGenerator", "replay a JSON-lines file")
