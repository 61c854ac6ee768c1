# Kitchen (docs/method/datasets.md): bowls, flat boards, small fruit-like objects; categories for the emitter.
prepare:
  stable:
    min_probability: 0.05
  decompose:
    # Bowls are thin-walled: CoACD's default search costs ~45 s per bowl here, `fast` ~8 s
    # with the same 16-hull cap (benchmarks/decompose.py).
    preset: fast
sequences:
  # Kitchen's emitter (docs/method/protocol.md): a category, an object of it, its most stable pose.
  generator: category
