"""Registrations of the built-in datasets, generators and methods (string entry points: cheap)."""

from packbench.registry import datasets, generators

datasets.register("blockout-v2", "packbench.build.catalog:blockout_recipe", "BlockOut polycubes")
datasets.register("general-v1", "packbench.build.catalog:general_recipe", "daily-life objects")
datasets.register("kitchen-v1", "packbench.build.catalog:kitchen_recipe", "bowls, boards, fruit")
datasets.register("abc-v1", "packbench.build.catalog:abc_recipe", "mechanical CAD parts")
datasets.register("cut-v1", "packbench.build.catalog:cut_recipe", "known optimum: 8 Voronoi pieces per solid (CI set)")
datasets.register("cut16-v1", "packbench.build.catalog:cut16_recipe", "known optimum: 16 Voronoi pieces")
datasets.register("cut32-v1", "packbench.build.catalog:cut32_recipe", "known optimum: 32 Voronoi pieces")
datasets.register("jigsaw16-v1", "packbench.build.catalog:jigsaw16_recipe", "known optimum: 16 non-convex pieces")

generators.register("uniform-v0", "packbench.datasets.sequences:UniformGenerator", "shape, pose, yaw uniform")
generators.register("category-v0", "packbench.datasets.sequences:CategoryGenerator", "Kitchen category emitter")
generators.register("from-file-v0", "packbench.datasets.sequences:FileGenerator", "replay a JSON-lines file")

# Placement methods (docs/method/heuristics.md); the learned methods live in packbench.learned.policy.
from packbench.registry import methods  # noqa: E402

_H = "packbench.baselines.heuristics"
methods.register("random-v0", f"{_H}:RandomMethod", "uniform over the resolution-complete set",
                 action_set="complete", name="random")
methods.register("random-candidate-v0", f"{_H}:RandomMethod", "uniform over the candidates",
                 action_set="candidates", name="random-candidate")
for _name, _cls, _desc in (
    ("ff", "FirstFit", "first fit in (θ, x, y) scan order"),
    ("mtpe", "MTPE", "lowest resulting centre of mass"),
    ("hm", "HeightmapMin", "least increase of the summed heightmap"),
    ("blbf", "BLBF", "bottom-most, left-most, back-most"),
):
    methods.register(f"{_name}-v0", f"{_H}:{_cls}", f"{_desc} (resolution-complete set)", action_set="complete")
    methods.register(f"{_name}-candidates-v0", f"{_H}:{_cls}", f"{_desc} (on the candidates)",
                     action_set="candidates")
methods.register("surface-candidates-v0", "packbench.baselines.surface:SurfaceEval",
                 "tuned surface evaluation, weights per dataset (on the candidates)", action_set="candidates")
_L = "packbench.learned.policy"
methods.register("ours-v0", f"{_L}:LearnedPolicy",
                 "candidate-Q policy π; with a buffer, π_s picks the object")
for _space, _what in (("complete", "every feasible θ x grid position (sorted by lz, first N)"),
                      ("inline", "θ and lx; ly at the lowest lz"), ("orientation", "θ; position at the lowest lz"),
                      ("heuristics", "which of FF / MTPE / HM / BLBF places the object")):
    methods.register(f"ours-{_space}-v0", f"{_L}:LearnedPolicy", f"π in action space {_space}: {_what} "
                     f"(needs --set env.action_space={_space})", action_space=_space, name=f"ours-{_space}")
methods.register("lfss-ours-v0", f"{_L}:LearnedPolicy", "LFSS picks the buffered object, π places it",
                 ordering="lfss", name="lfss-ours")
methods.register("pis-blbf-v0", f"{_L}:LearnedOrderHeuristic", "π_s picks the buffered object, BLBF places it "
                 "(resolution-complete set)", heuristic="blbf", name="pis-blbf")
