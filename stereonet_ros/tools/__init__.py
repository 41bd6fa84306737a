"""Console tools beside the product: the commands table every console script enters through
(``commands``: extras named instead of tracebacks), benchmarks (``bench``, ``node_bench``,
``replay_bench``), ONNX export, the demo (the main job), the GPU check and what they share. They
may import any layer; no layer imports them."""
